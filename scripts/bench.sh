#!/usr/bin/env bash
# The AO engine's headline benchmark as a markdown table: the exact fast path on the synthetic
# 5000 x 5000 DEM (radius 30, 20 rays, step 1, all threads) and fast vs f64 reference on a crop.
# TERRAIN_AO_BENCH_SIZE=2000 for a quicker run. Criterion benches: cargo bench --bench kernel.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
lscpu | grep -E 'Model name|^CPU\(s\)' | sed 's/  */ /g' >&2 || true
TERRAIN_AO_REPORT=1 cargo bench --quiet --bench table
