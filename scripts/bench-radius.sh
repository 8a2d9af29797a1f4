#!/usr/bin/env bash
# bench-radius.sh: exact AO samples/s at radius 100 and 300 against radius 30 on the same
# synthetic DEM in alternating rounds (medians and ratios), and at radius 30 on 5000 x 5000,
# all in memory (issue #15; `benches/radius.rs` documents the knobs). Then, unless
# TERRAIN_AO_BENCH_CLI=0, the fixed costs of a small render: a 2000 x 2000 synthetic GeoTIFF
# through the CLI at radius 30 with TERRAIN_AO_TIMINGS=1, the phase marks put between the
# process's start and exit, three runs (TERRAIN_AO_BENCH_CLI_RUNS) of each binary in
# TERRAIN_AO_BENCH_BINS (default this tree's release build; several alternate, run by run),
# then per binary the median of every phase and of the process's time over the kernel's busy
# time. TERRAIN_AO_BENCH_INMEM=0 skips the in-memory part.
# Examples: bash scripts/bench-radius.sh
#           TERRAIN_AO_BENCH_ROUNDS=9 TERRAIN_AO_BENCH_BIG=0 bash scripts/bench-radius.sh
#           TERRAIN_AO_SIMD=scalar TERRAIN_AO_BENCH_SIZE=1000 bash scripts/bench-radius.sh
#           TERRAIN_AO_BENCH_INMEM=0 TERRAIN_AO_BENCH_CLI_RUNS=7 \
#             TERRAIN_AO_BENCH_BINS="/tmp/base/terrain-ao target/release/terrain-ao" bash scripts/bench-radius.sh
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
echo "# $(date -u '+%Y-%m-%d %H:%M UTC'), $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) CPUs"
[ "${TERRAIN_AO_BENCH_INMEM:-1}" = 0 ] || TERRAIN_AO_REPORT=1 cargo bench --bench radius
[ "${TERRAIN_AO_BENCH_CLI:-1}" = 0 ] && exit 0
bins=${TERRAIN_AO_BENCH_BINS:-}
if [ -z "$bins" ]; then
  cargo build --release -q
  bins=target/release/terrain-ao
fi
runs=${TERRAIN_AO_BENCH_CLI_RUNS:-3}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3=/usr/bin/python3
[ -x "$python3" ] || python3=python3
"$python3" - "$tmp/dem.tif" <<'PY'
import sys
import numpy as np
from osgeo import gdal, osr
n = 2000
y, x = np.mgrid[0:n, 0:n].astype(np.float64)
z = (800 + 300 * np.sin(x / 97.0) * np.cos(y / 131.0) + 120 * np.sin((x + 2 * y) / 37.0)
     + 40 * np.cos((3 * x - y) / 13.0) + 0.5 * ((x * 7 + y * 13) % 17))
d = gdal.GetDriverByName('GTiff').Create(sys.argv[1], n, n, 1, gdal.GDT_Float32,
                                         ['TILED=YES', 'COMPRESS=DEFLATE'])
d.SetGeoTransform([500000, 10, 0, 5000000, 0, -10])
s = osr.SpatialReference()
s.ImportFromEPSG(32631)
d.SetProjection(s.ExportToWkt())
d.GetRasterBand(1).WriteArray(z.astype(np.float32))
d = None
PY
echo
echo "2000 x 2000 synthetic GeoTIFF (deflate, tiled), ao --radius 30 --quality exact, default threads and block; $(uptime)"
: > "$tmp/phases"
for run in $(seq 1 "$runs"); do
  for bin in $bins; do
    rm -f "$tmp/out.tif"
    start=$(date +%s.%N)
    TERRAIN_AO_TIMINGS=1 "$bin" ao "$tmp/dem.tif" "$tmp/out.tif" --radius 30 --quality exact 2> "$tmp/err" > "$tmp/log"
    end=$(date +%s.%N)
    echo "run $run, $bin:"
    # Each phase as "bin<TAB>phase<TAB>ms" into $tmp/phases for the medians, and printed.
    awk -v s="$start" -v e="$end" -v bin="$bin" -v out="$tmp/phases" '
      function rec(what, ms) { printf "%s\t%s\t%.3f\n", bin, what, ms >> out }
      /^timing:/ { u = $5; gsub(/\)/, "", u); what = $0; sub(/^timing: [^)]*\) /, "", what);
                   if (!first) { printf "  %8.1f ms  process start to render start\n", (u - s) * 1e3;
                                 rec("process start to render start", (u - s) * 1e3); first = u; prev = u }
                   printf "  %8.1f ms  %s (+%.1f ms)\n", (u - first) * 1e3, what, (u - prev) * 1e3;
                   if (u != first) rec(what, (u - prev) * 1e3); prev = u }
      /^wrote/ { k = $0; sub(/.*; kernel /, "", k); sub(/ s busy.*/, "", k); kernel = k * 1e3 }
      END { printf "  %8.1f ms  process exit (+%.1f ms after the render), %.1f ms in all\n", (e - first) * 1e3, (e - prev) * 1e3, (e - s) * 1e3;
            rec("after the render to process exit", (e - prev) * 1e3); rec("process in all", (e - s) * 1e3);
            if (kernel > 0) { rec("kernel busy (summary line)", kernel); rec("process / kernel busy (x 1000)", (e - s) * 1e6 / kernel) } }
    ' "$tmp/err" "$tmp/log"
    grep -h "^wrote" "$tmp/err" "$tmp/log" | sed 's/^/  /' || true
  done
done
echo
echo "medians over $runs runs (ms; the ratio x 1000):"
for bin in $bins; do
  echo "$bin:"
  awk -F '\t' -v bin="$bin" '$1 == bin { if (!($2 in n)) order[++k] = $2; v[$2, ++n[$2]] = $3 }
    END { for (i = 1; i <= k; i++) { p = order[i]; m = n[p];
            for (a = 1; a <= m; a++) for (b = a + 1; b <= m; b++) if (v[p, b] < v[p, a]) { t = v[p, a]; v[p, a] = v[p, b]; v[p, b] = t }
            med = (m % 2) ? v[p, (m + 1) / 2] : (v[p, m / 2] + v[p, m / 2 + 1]) / 2;
            printf "  %9.1f  %s (min %.1f, max %.1f)\n", med, p, v[p, 1], v[p, m] } }' "$tmp/phases"
done
