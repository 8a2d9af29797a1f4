#!/usr/bin/env bash
# bench-small-radius.sh BASE NEW [ROUNDS]: the two small-radius cases of issue #15 (radius 10 /
# 20 rays on 2000 x 2000, radius 5 / 8 rays on 5000 x 5000, --quality exact) with two binaries
# alternated (which goes first alternates by round); prints each run's kernel CPU-s (summary
# line) and the per-round ratio NEW / BASE. The DEMs are scripts/bench-output.sh's, made in
# BENCH_DEM_DIR (default /tmp/terrain-ao-bench) if missing:
#   BENCH_OUTPUT_DIR=/tmp/terrain-ao-bench BENCH_OUTPUT_SIZES="2000 5000" BENCH_OUTPUT_RUNS=0 bash scripts/bench-output.sh
set -euo pipefail
[ $# -ge 2 ] || { echo "usage: $0 BASE NEW [ROUNDS]" >&2; exit 2; }
root=$(cd "$(dirname "$0")/.." && pwd)
dir=${BENCH_DEM_DIR:-/tmp/terrain-ao-bench}
if [ ! -s "$dir/dem2000.tif" ] || [ ! -s "$dir/dem5000.tif" ]; then
  BENCH_OUTPUT_DIR=$dir BENCH_OUTPUT_SIZES="2000 5000" BENCH_OUTPUT_RUNS=0 BENCH_OUTPUT_BINS=true \
    bash "$root/scripts/bench-output.sh" > /dev/null
fi
declare -A BIN=([base]=$1 [new]=$2)
rounds=${3:-7}
cpu() { sed -n 's/.*busy, \([0-9.]*\) CPU-s.*/\1/p'; }
echo "# $(date -u '+%Y-%m-%d %H:%M:%S UTC'), $(lscpu | sed -n 's/^Model name: *//p'), load $(cut -d' ' -f1-3 /proc/loadavg)"
for round in $(seq 1 "$rounds"); do
  if [ $((round % 2)) = 1 ]; then order="base new"; else order="new base"; fi
  for case in "dem2000.tif 10 20" "dem5000.tif 5 8"; do
    set -- $case
    line="round $round $1 r$2 rays$3:"
    declare -A v=()
    for b in $order; do
      rm -f "$dir/out-$b.tif"
      v[$b]=$("${BIN[$b]}" ao "$dir/$1" "$dir/out-$b.tif" --radius "$2" --rays "$3" --quality exact 2>&1 | cpu)
      line="$line $b ${v[$b]}"
    done
    echo "$line ratio $(awk -v n="${v[new]}" -v b="${v[base]}" 'BEGIN { printf "%.3f", n / b }')"
  done
done
