#!/usr/bin/env bash
# bench-output.sh: what the output stage costs on top of the kernel (issue #13). For each size
# (BENCH_OUTPUT_SIZES, default "5000"; add 20000 for the issue's second case) a synthetic
# float32 DEM (scripts/synthetic-dem.py) is rendered with
# `ao --radius 30 --rays 20` and default flags, TERRAIN_AO_TIMINGS=1, BENCH_OUTPUT_RUNS times
# (default 3), alternating the binaries given in BENCH_OUTPUT_BINS (default: this checkout's
# release build; e.g. "/path/old /path/new" to compare in one run). Per run: the process's wall
# time, the kernel's busy time (summary line: some block in its kernel), the kernel's own time
# (its CPU time over the threads, encoding excluded: what the kernel alone would take on idle
# cores; the busy time also counts the encoding that runs on one worker while the other is in
# a kernel), the finish (the time from the last block handed over to the writer being done),
# and the ratios the issue asks about.
# With BENCH_OUTPUT_ASSEMBLE=N (e.g. 10000) it also renders 4 shards of an N x N DEM
# (--quality fast), times the shards, and `assemble` against `cp` of the part files and of the
# shards' tile packs on the same disk (BENCH_OUTPUT_RUNS rounds, binaries alternating).
# Work files go to BENCH_OUTPUT_DIR (default: a temporary directory, removed at the end).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
echo "# $(date -u '+%Y-%m-%d %H:%M UTC'), $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) CPUs; load: $(cut -d' ' -f1-3 /proc/loadavg)"
if [ -z "${BENCH_OUTPUT_BINS:-}" ]; then
  cargo build --release -q
  BENCH_OUTPUT_BINS=$root/target/release/terrain-ao
fi
if [ -n "${BENCH_OUTPUT_DIR:-}" ]; then
  tmp=$BENCH_OUTPUT_DIR; mkdir -p "$tmp"
else
  tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
fi
python3=/usr/bin/python3
[ -x "$python3" ] || python3=python3
make_dem() { # make_dem N PATH
  [ -s "$2" ] && return 0
  "$python3" "$root/scripts/synthetic-dem.py" "$1" "$2"
}
# One render with the phase marks: prints "wall kernel finish kernel_own".
one_run() { # one_run BIN DEM OUT
  rm -f "$3"
  local start end
  start=$(date +%s.%N)
  TERRAIN_AO_TIMINGS=1 "$1" ao "$2" "$3" --radius 30 --rays 20 2> "$tmp/err" > /dev/null
  end=$(date +%s.%N)
  awk -v s="$start" -v e="$end" '
    /^timing:/ && /every block computed/ { last = $5 }
    /^timing:/ && /writer done/ { done = $5 }
    /^wrote/ { for (i = 1; i <= NF; i++) { if ($i == "kernel") k = $(i + 1); if ($i == "CPU-s" && $(i + 1) == "on") { c = $(i - 1); t = $(i + 2) } } }
    END { gsub(/\)/, "", last); gsub(/\)/, "", done); printf "%.3f %.3f %.3f %.3f\n", e - s, k, done - last, (t > 0) ? c / t : k }
  ' "$tmp/err"
}
for n in ${BENCH_OUTPUT_SIZES-5000}; do
  dem=$tmp/dem$n.tif
  make_dem "$n" "$dem"
  echo
  echo "$n x $n synthetic float32 DEM, ao --radius 30 --rays 20, default flags (u8 DEFLATE COG):"
  printf '  %-32s %4s %7s %9s %8s %8s %15s %13s %10s\n' binary run wall_s kernel_s own_s finish_s process/kernel process/own finish/wall
  for run in $(seq 1 "${BENCH_OUTPUT_RUNS:-3}"); do
    for bin in $BENCH_OUTPUT_BINS; do
      read -r wall kernel finish own < <(one_run "$bin" "$dem" "$tmp/out.tif")
      awk -v b="$bin" -v r="$run" -v w="$wall" -v k="$kernel" -v f="$finish" -v o="$own" \
        'BEGIN { printf "  %-32s %4d %7.2f %9.2f %8.2f %8.3f %14.3fx %12.3fx %9.1f%%\n", b, r, w, k, o, f, w / k, w / o, 100 * f / w }'
    done
  done
done
if [ -n "${BENCH_OUTPUT_ASSEMBLE:-}" ]; then
  n=$BENCH_OUTPUT_ASSEMBLE
  dem=$tmp/dem$n.tif
  make_dem "$n" "$dem"
  echo
  echo "assemble of 4 shards of $n x $n (ao --quality fast), against cp of what it reads:"
  echo "  (shards_s: the 4 shards one after the other; packs: the shards' tile packs, parts: their part files, if any;"
  echo "   shards_mb: what the shards left in their directory)"
  for run in $(seq 1 "${BENCH_OUTPUT_RUNS:-1}"); do
  for bin in $BENCH_OUTPUT_BINS; do
    parts=$tmp/parts; rm -rf "$parts" "$tmp/assembled.tif" "$tmp/copy"; mkdir -p "$tmp/copy"
    s=$(date +%s.%N)
    for i in 0 1 2 3; do
      "$bin" ao "$dem" "$parts" --quality fast --shard "$i/4" -q 2>/dev/null || "$bin" ao "$dem" "$parts" --quality fast --shard "$i/4" > /dev/null 2>&1
    done
    e=$(date +%s.%N); shards_s=$(awk -v s="$s" -v e="$e" 'BEGIN { printf "%.2f", e - s }')
    # Shards of blocks of whole tiles leave no part files, only their packs.
    tif_bytes=$( (cat "$parts"/*.tif 2>/dev/null || true) | wc -c)
    pack_bytes=$( (cat "$parts"/*.tiles 2>/dev/null || true) | wc -c)
    sync
    cp_parts=0
    if [ "$tif_bytes" -gt 0 ]; then
      s=$(date +%s.%N); cp "$parts"/*.tif "$tmp/copy/"; sync; e=$(date +%s.%N)
      cp_parts=$(awk -v s="$s" -v e="$e" 'BEGIN { printf "%.3f", e - s }')
    fi
    cp_packs=0
    if [ "$pack_bytes" -gt 0 ]; then
      s=$(date +%s.%N); cp "$parts"/*.tiles "$tmp/copy/"; sync; e=$(date +%s.%N)
      cp_packs=$(awk -v s="$s" -v e="$e" 'BEGIN { printf "%.3f", e - s }')
    fi
    rm -rf "$tmp/copy"
    s=$(date +%s.%N); "$bin" assemble "$parts" "$tmp/assembled.tif" > /dev/null 2>&1; sync; e=$(date +%s.%N)
    out_bytes=$(wc -c < "$tmp/assembled.tif")
    dir_bytes=$(du -sb "$parts" | cut -f1)
    awk -v b="$bin" -v s="$s" -v e="$e" -v cpt="$cp_parts" -v cpk="$cp_packs" -v tb="$tif_bytes" -v pb="$pack_bytes" -v ob="$out_bytes" -v sh="$shards_s" -v db="$dir_bytes" \
      'BEGIN { t = e - s; printf "  %-40s shards_s %6.2f  shards_mb %4.0f  assemble %.3f s (%4.0f MB/s of output)  cp parts %.3f s (%.0f MB)  cp packs %.3f s (%.0f MB)  assemble/cp-of-packs %.1fx\n", b, sh, db / 1e6, t, ob / t / 1e6, cpt, tb / 1e6, cpk, pb / 1e6, (cpk > 0 ? t / cpk : 0) }'
  done
  done
fi
