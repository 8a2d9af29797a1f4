#!/usr/bin/env bash
# Sets up (GDAL if missing) and runs the whole test suite (unit, contract, block matrix, CLI).
# Tests are built optimised: they compare the fast path with the f64 reference on real DEMs.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo test --release "$@"
