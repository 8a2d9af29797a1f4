#!/usr/bin/env bash
# One shard of a terrain-ao render, as a Slurm array task. Submit with submit.sh (or
# `sbatch --array=0-$((N-1)) ao-array.sbatch`); the shard index and count come from
# SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT (`--shard auto`). A requeued or restarted task
# resumes from its own journal.
#
# Knobs (environment, exported to the job by sbatch):
#   TERRAIN_AO  path to the terrain-ao binary (default: terrain-ao on PATH)
#   DEM         input DEM, readable from every node (required)
#   OUTDIR      shared output directory for the shards' journals and tile packs (required)
#   AO_ARGS     extra `terrain-ao ao` flags, identical for every shard (e.g. "--radius 50")
#SBATCH --job-name=terrain-ao
#SBATCH --cpus-per-task=2
#SBATCH --requeue
set -euo pipefail
: "${DEM:?set DEM}" "${OUTDIR:?set OUTDIR}"
# shellcheck disable=SC2086  # AO_ARGS is a list of flags
exec "${TERRAIN_AO:-terrain-ao}" ao "$DEM" "$OUTDIR" --shard auto --quiet \
  --threads "${SLURM_CPUS_PER_TASK:-2}" ${AO_ARGS:-}
