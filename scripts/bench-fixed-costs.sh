#!/usr/bin/env bash
# bench-fixed-costs.sh: where a small render's time goes (issue #15), phase by phase, from
# the render's own phase marks (TERRAIN_AO_TIMINGS=1, each with its Unix time) and the shell's
# clock before the launch and after the exit. A synthetic float32 DEM of BENCH_FIXED_SIZE
# cells a side (default 2000; scripts/synthetic-dem.py) is
# rendered with `ao --radius 30 --rays 20` and default flags BENCH_FIXED_RUNS times (default
# 5), alternating the binaries of BENCH_FIXED_BINS (default: this checkout's release build).
# Prints, per binary, the median of each phase in milliseconds, the kernel's busy time from
# the summary line, and the whole process against it.
# Work files go to BENCH_FIXED_DIR (default: a temporary directory, removed at the end).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
echo "# $(date -u '+%Y-%m-%d %H:%M UTC'), $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) CPUs; load: $(cut -d' ' -f1-3 /proc/loadavg)"
if [ -z "${BENCH_FIXED_BINS:-}" ]; then
  cargo build --release -q
  BENCH_FIXED_BINS=$root/target/release/terrain-ao
fi
if [ -n "${BENCH_FIXED_DIR:-}" ]; then
  tmp=$BENCH_FIXED_DIR; mkdir -p "$tmp"
else
  tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
fi
n=${BENCH_FIXED_SIZE:-2000}
dem=$tmp/dem$n.tif
python3=/usr/bin/python3
[ -x "$python3" ] || python3=python3
if [ ! -s "$dem" ]; then
  "$python3" "$root/scripts/synthetic-dem.py" "$n" "$dem"
fi
# One run: prints the phases (ms) as "name=value" words.
one_run() { # one_run BIN
  rm -f "$tmp/out.tif"
  local start end
  start=$(date +%s.%N)
  TERRAIN_AO_TIMINGS=1 "$1" ao "$dem" "$tmp/out.tif" --radius 30 --rays 20 2> "$tmp/err" > /dev/null
  end=$(date +%s.%N)
  awk -v s="$start" -v e="$end" '
    function at(what) { for (i = 1; i <= NF; i++) if ($i == "(unix") { t = $(i + 1); sub(/\)/, "", t); m[what] = t } }
    /^timing:/ && / render starts/ { at("start") }
    /^timing:/ && / input open/ { at("open") }
    /^timing:/ && / reader.s dataset open/ { at("ready") }
    /^timing:/ && / first block.s kernel starts/ { at("k0") }
    /^timing:/ && / every block computed/ { at("k1") }
    /^timing:/ && / writer done/ { at("done") }
    /^timing:/ && / render ends/ { at("end") }
    /^wrote/ { for (i = 1; i <= NF; i++) if ($i == "kernel") k = $(i + 1) }
    END {
      printf "launch=%.1f open=%.1f setup=%.1f first_block=%.1f kernel_phase=%.1f finish=%.1f end=%.1f exit=%.1f wall=%.1f kernel_busy=%.1f\n",
        1e3 * (m["start"] - s), 1e3 * (m["open"] - m["start"]), 1e3 * (m["ready"] - m["open"]),
        1e3 * (m["k0"] - m["ready"]), 1e3 * (m["k1"] - m["k0"]), 1e3 * (m["done"] - m["k1"]),
        1e3 * (m["end"] - m["done"]), 1e3 * (e - m["end"]), 1e3 * (e - s), 1e3 * k
    }' "$tmp/err"
}
echo "$n x $n synthetic float32 DEM, ao --radius 30 --rays 20, default flags; medians of ${BENCH_FIXED_RUNS:-5} runs (ms):"
echo "  launch: exec to the render's start (the dynamic loader, GDAL's set-up); open: the input and its range;"
echo "  setup: plan, pool, lock, staging, reader; first_block: its read; kernel_phase: first kernel start to the"
echo "  last block handed over; finish: from there to the COG in place; end, exit: the render's and the process's"
for run in $(seq 1 "${BENCH_FIXED_RUNS:-5}"); do
  for bin in $BENCH_FIXED_BINS; do
    echo "$bin $(one_run "$bin")"
  done
done > "$tmp/runs"
median() { sort -n | awk '{ a[NR] = $1 } END { print (NR % 2) ? a[(NR + 1) / 2] : (a[NR / 2] + a[NR / 2 + 1]) / 2 }'; }
for bin in $BENCH_FIXED_BINS; do
  line="  $bin:"
  for name in launch open setup first_block kernel_phase finish end exit wall kernel_busy; do
    m=$(grep "^$bin " "$tmp/runs" | tr ' ' '\n' | sed -n "s/^$name=//p" | median)
    line="$line $name $m"
    eval "med_$name=$m"
  done
  echo "$line"
  awk -v w="$med_wall" -v k="$med_kernel_busy" 'BEGIN { printf "    process / kernel busy (medians): %.3fx\n", w / k }'
done
