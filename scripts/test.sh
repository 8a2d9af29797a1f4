#!/usr/bin/env bash
# Sets up (GDAL if missing) and runs the whole test suite: unit tests, the AO contract, the
# block/thread matrix, the streaming engine (COG, resume after SIGKILL, failures), shards and
# the CLI. Tests are built optimised: they compare the fast path with the f64 reference.
# As root with CI=true (or TERRAIN_AO_SLURM_TEST=1) it also runs the end-to-end test against a
# real single-node Slurm (scripts/slurm/test-local-slurm.sh, which installs slurm-wlm).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo test --release "$@"
if [ "${TERRAIN_AO_SLURM_TEST:-${CI:-}}" = "1" ] || [ "${TERRAIN_AO_SLURM_TEST:-${CI:-}}" = "true" ]; then
  cargo build --release --quiet
  bash scripts/slurm/test-local-slurm.sh
  echo "1 passed, 0 failed: slurm end-to-end"
fi
