#!/usr/bin/env bash
# The resume of a killed render, binary against binary: each round renders DEM with every
# binary given, kills it (SIGKILL) once its journal lists half of the blocks, then resumes it
# with TERRAIN_AO_TIMINGS=1 and prints the resumed run's wall time, the blocks it resumed,
# its verification of what the killed run left (from the output's lock to the staging file,
# journal and tile store open), its finish (from the last block handed over to the writer's
# end: the COG phase), the tiles that finish made, and the tiles it kept of the tile store. Binaries alternate within each round (this
# VM drifts); compare medians.
#   usage: scripts/bench-resume.sh ROUNDS DEM BIN [BIN...]   (extra ao flags in $EXTRA)
set -euo pipefail
rounds=$1 dem=$2
shift 2
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
blocks_of() { # the block count a clean render reports
  "$1" ao "$dem" "$work/clean.tif" $EXTRA 2>&1 | sed -n 's/.* cells, \([0-9]*\) blocks.*/\1/p'
  rm -f "$work/clean.tif"
}
EXTRA="--checkpoint-secs 0.2 ${EXTRA:-}"
n=$(blocks_of "$1")
echo "# $dem, $n blocks, flags: $EXTRA; kill at $((n / 2)) journaled blocks"
printf '%-12s %5s %8s %7s %9s %9s %6s %6s\n' binary round wall_s resumed verify_ms finish_ms made kept
for r in $(seq 1 "$rounds"); do
  for bin in "$@"; do
    out="$work/o.tif"
    rm -f "$work"/o.tif*
    "$bin" ao "$dem" "$out" $EXTRA 2>/dev/null &
    pid=$!
    while kill -0 "$pid" 2>/dev/null; do
      done_blocks=$(grep -c '^done ' "$out.partial.journal" 2>/dev/null || true)
      if [ "${done_blocks:-0}" -ge $((n / 2)) ]; then
        kill -9 "$pid" 2>/dev/null || true
        break
      fi
      sleep 0.005
    done
    wait "$pid" 2>/dev/null || true
    if [ -e "$out" ]; then
      echo "$bin round $r: finished before the kill" >&2
      continue
    fi
    t0=$(date +%s.%N)
    log=$(TERRAIN_AO_TIMINGS=1 "$bin" ao "$dem" "$out" $EXTRA 2>&1)
    t1=$(date +%s.%N)
    ms() { grep -F "$1" <<<"$log" | head -1 | sed -n 's/^timing: +\([0-9.]*\) ms.*/\1/p'; }
    last=$(ms "every block computed")
    writer=$(ms "writer done")
    locked=$(ms "output checked and locked")
    opened=$(ms "staging output and journal open")
    resumed=$(grep -o '[0-9]* resumed)' <<<"$log" | grep -o '^[0-9]*' || echo -)
    made=$(grep -o 'the finish made [0-9]*' <<<"$log" | grep -o '[0-9]*$' || echo -)
    kept=$(grep -o 'resuming: [0-9]* tile(s) of the tile store kept' <<<"$log" | grep -o '[0-9][0-9]*' || echo 0)
    printf '%-12s %5s %8.3f %7s %9.1f %9.1f %6s %6s\n' "$(basename "$bin")" "$r" \
      "$(echo "$t1 - $t0" | bc)" "$resumed" "$(echo "$opened - $locked" | bc)" \
      "$(echo "$writer - $last" | bc)" "$made" "$kept"
  done
done
