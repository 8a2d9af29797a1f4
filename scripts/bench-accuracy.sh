#!/usr/bin/env bash
# The speed-for-accuracy trade of every --quality preset, measured: runs
# `cargo bench --bench accuracy` (three real DEMs from ../shared/dem plus the synthetic
# 5000 x 5000 mountains, radius 10/30/100/300) and writes its markdown tables into docs/performance.md
# between the <!-- accuracy-table --> markers. TERRAIN_AO_BENCH_SIZE / TERRAIN_AO_BENCH_RADII
# shorten a trial run (then pass --no-write to leave docs/performance.md alone);
# TERRAIN_AO_BENCH_REPS sets the rounds (3; the published table used 5).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
out=$(mktemp)
trap 'rm -f "$out"' EXIT
lscpu | grep -E 'Model name|^CPU\(s\)' | sed 's/  */ /g' >&2 || true
TERRAIN_AO_REPORT=1 cargo bench --quiet --bench accuracy | tee "$out"
if [ "${1:-}" != "--no-write" ]; then
  python3 - "$out" <<'PY'
import re, sys
table = open(sys.argv[1]).read().strip()
readme = open("docs/performance.md").read()
start, end = "<!-- accuracy-table -->", "<!-- /accuracy-table -->"
i, j = readme.index(start) + len(start), readme.index(end)
open("docs/performance.md", "w").write(readme[:i] + "\n" + table + "\n" + readme[j:])
PY
  echo "docs/performance.md updated (add the date and the CPU above the table)" >&2
fi
