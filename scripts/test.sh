#!/usr/bin/env bash
# Sets up (GDAL if missing) and runs the whole test suite: unit tests, the AO contract, the
# block/thread matrix, the streaming engine (COG, resume after SIGKILL, failures), shards,
# hillshade vs gdaldem, recipes and the CLI. Tests are built optimised: they compare the fast
# path with the f64 reference. As root with CI=true (or TERRAIN_AO_SLURM_TEST=1) it also runs
# the end-to-end test against a real single-node Slurm (scripts/slurm/test-local-slurm.sh,
# which installs slurm-wlm). The last line totals every test run.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
log=$(mktemp)
trap 'rm -f "$log"' EXIT
set +e
cargo test --release "$@" 2>&1 | tee "$log"
status=${PIPESTATUS[0]}
set -e
read -r passed failed < <(awk '/^test result:/ {
    for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i }
  } END { print p + 0, f + 0 }' "$log")
if [ "$status" -ne 0 ]; then
  echo "$passed passed, $failed failed"
  exit "$status"
fi
if [ "${TERRAIN_AO_SLURM_TEST:-${CI:-}}" = "1" ] || [ "${TERRAIN_AO_SLURM_TEST:-${CI:-}}" = "true" ]; then
  cargo build --release --quiet
  bash scripts/slurm/test-local-slurm.sh
  passed=$((passed + 1))
fi
echo "$passed passed, $failed failed"
