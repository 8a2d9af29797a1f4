#!/usr/bin/env bash
# What the streaming engine costs on top of the kernel (benches/pipeline.rs, a report generator):
# the synthetic mountains written as a tiled GeoTIFF, the kernel alone in memory against the full
# `ao` pipeline in alternating rounds. TERRAIN_AO_BENCH_SIZE, _REPS, _COMPRESS, _RADIUS, _RAYS
# as documented in benches/pipeline.rs.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
lscpu | grep -E 'Model name|^CPU\(s\)' | sed 's/  */ /g' >&2 || true
TERRAIN_AO_REPORT=1 cargo bench --quiet --bench pipeline
