#!/usr/bin/env bash
# bench-radius.sh: exact AO samples/s at radius 100 and 300 against radius 30 on the same
# synthetic DEM in alternating rounds (medians and ratios), and at radius 30 on 5000 x 5000,
# all in memory (issue #15; `benches/radius.rs` documents the knobs). Then, unless
# TERRAIN_AO_BENCH_CLI=0, the fixed costs of a small render: a 2000 x 2000 synthetic GeoTIFF
# through the CLI at radius 30 with TERRAIN_AO_TIMINGS=1, the phase marks put between the
# process's start and exit, three runs.
# Examples: bash scripts/bench-radius.sh
#           TERRAIN_AO_BENCH_ROUNDS=9 TERRAIN_AO_BENCH_BIG=0 bash scripts/bench-radius.sh
#           TERRAIN_AO_SIMD=scalar TERRAIN_AO_BENCH_SIZE=1000 bash scripts/bench-radius.sh
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
echo "# $(date -u '+%Y-%m-%d %H:%M UTC'), $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) CPUs"
TERRAIN_AO_REPORT=1 cargo bench --bench radius
[ "${TERRAIN_AO_BENCH_CLI:-1}" = 0 ] && exit 0
cargo build --release -q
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
echo "2000 x 2000 synthetic GeoTIFF (deflate, tiled), ao --radius 30 --quality exact, default threads and block:"
for run in 1 2 3; do
  rm -f "$tmp/out.tif"
  start=$(date +%s.%N)
  TERRAIN_AO_TIMINGS=1 target/release/terrain-ao ao "$tmp/dem.tif" "$tmp/out.tif" --radius 30 --quality exact 2> "$tmp/err" > "$tmp/log"
  end=$(date +%s.%N)
  echo "run $run:"
  awk -v s="$start" -v e="$end" '
    /^timing:/ { u = $5; gsub(/\)/, "", u); what = $0; sub(/^timing: [^)]*\) /, "", what);
                 if (!first) { printf "  %8.1f ms  process start to render start\n", (u - s) * 1e3; first = u; prev = u }
                 printf "  %8.1f ms  %s (+%.1f ms)\n", (u - first) * 1e3, what, (u - prev) * 1e3; prev = u }
    END { printf "  %8.1f ms  process exit (+%.1f ms after the render), %.1f ms in all\n", (e - first) * 1e3, (e - prev) * 1e3, (e - s) * 1e3 }
  ' "$tmp/err"
  grep -h "^wrote" "$tmp/err" "$tmp/log" | sed 's/^/  /' || true
done
