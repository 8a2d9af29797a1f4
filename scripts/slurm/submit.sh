#!/usr/bin/env bash
# Submits a sharded terrain-ao render to Slurm: an array job of SHARDS tasks, then the
# assemble job with --dependency=afterok on the whole array. Prints both job ids.
#
#   DEM=dem.tif OUTDIR=/shared/parts OUT=/shared/ao.tif SHARDS=16 AO_ARGS="--radius 50" \
#     scripts/slurm/submit.sh [--wait] [extra sbatch flags, e.g. --partition=batch]
#
# --wait blocks until the assemble job has finished and exits with its status.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
: "${DEM:?set DEM}" "${OUTDIR:?set OUTDIR}" "${OUT:?set OUT}"
shards=${SHARDS:-4}
wait_flag=()
if [ "${1:-}" = "--wait" ]; then
  wait_flag=(--wait)
  shift
fi
export DEM OUTDIR OUT AO_ARGS="${AO_ARGS:-}" ASSEMBLE_ARGS="${ASSEMBLE_ARGS:-}"
export TERRAIN_AO="${TERRAIN_AO:-$(command -v terrain-ao || echo terrain-ao)}"
mkdir -p "$OUTDIR"
array=$(sbatch --parsable --export=ALL --array="0-$((shards - 1))" \
  --output="$OUTDIR/slurm-%A_%a.out" "$@" "$here/ao-array.sbatch")
array=${array%%;*}
echo "array job $array ($shards shards)"
assemble=$(sbatch --parsable --export=ALL --dependency="afterok:$array" --kill-on-invalid-dep=yes \
  --output="$OUTDIR/slurm-assemble-%j.out" "${wait_flag[@]}" "$@" "$here/assemble.sbatch")
echo "assemble job ${assemble%%;*} (after $array)"
