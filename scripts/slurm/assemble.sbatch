#!/usr/bin/env bash
# Assembles the parts of a sharded terrain-ao render into one COG. submit.sh makes it depend
# on the array job with --dependency=afterok, so it runs only when every shard succeeded.
#
# Knobs: TERRAIN_AO (binary), OUTDIR (the shards' directory), OUT (final COG path),
#        ASSEMBLE_ARGS (extra flags, e.g. "--memory 2048").
#SBATCH --job-name=terrain-ao-assemble
#SBATCH --cpus-per-task=2
set -euo pipefail
: "${OUTDIR:?set OUTDIR}" "${OUT:?set OUT}"
# shellcheck disable=SC2086
exec "${TERRAIN_AO:-terrain-ao}" assemble "$OUTDIR" "$OUT" --quiet ${ASSEMBLE_ARGS:-}
