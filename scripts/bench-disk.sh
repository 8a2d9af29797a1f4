#!/usr/bin/env bash
# Peak disk use of one render: renders DEM with each binary given (in that order, into a
# fresh directory under DIR) at the defaults and prints its wall time, the peak of the file
# system's used bytes during the render minus before (`df`: an unnamed temporary file is
# invisible to `du`), the finish (last block handed over to the writer's end) and the COG's
# size. Run it twice with the binaries in both orders: the VM drifts.
#   usage: scripts/bench-disk.sh DEM DIR BIN [BIN...]   (extra ao flags in $EXTRA)
set -euo pipefail
dem=$1 dir=$2
shift 2
for bin in "$@"; do
  d="$dir/bench-disk-$(basename "$bin")"
  rm -rf "$d"
  mkdir -p "$d"
  base=$(df -B1 --output=used "$d" | tail -1)
  t0=$(date +%s.%N)
  TERRAIN_AO_TIMINGS=1 "$bin" ao "$dem" "$d/o.tif" ${EXTRA:-} 2>"$d/err" &
  pid=$!
  peak=0
  while kill -0 "$pid" 2>/dev/null; do
    used=$(( $(df -B1 --output=used "$d" | tail -1) - base ))
    [ "$used" -gt "$peak" ] && peak=$used
    sleep 0.2
  done
  wait "$pid"
  t1=$(date +%s.%N)
  fin=$(awk '/every block computed/ {a=$2} /writer done/ {b=$2}
    END {gsub(/\+/, "", a); gsub(/\+/, "", b); print b - a}' "$d/err")
  echo "$(basename "$bin") wall_s=$(echo "$t1 - $t0" | bc) peak_disk_bytes=$peak" \
    "finish_ms=$fin cog_bytes=$(stat -c %s "$d/o.tif")"
  rm -rf "$d"
done
