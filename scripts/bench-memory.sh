#!/usr/bin/env bash
# The memory proof: renders a synthetic 40,000 x 40,000 float32 DEM (1.6 G cells, 6 GB of
# elevations) with --memory 512 and checks that the peak resident set stays below 512 MiB.
#
#   scripts/bench-memory.sh [WORKDIR]
#
# The DEM is one seamless 4000 x 4000 tile (periodic relief, EPSG:32631, 10 m cells) referenced
# 100 times by a VRT (10 x 10 grid), so it costs 64 MB of disk. The render uses the default
# radius and rays (30, 20: about 4 minutes on 2 cores); BENCH_MEMORY_RADIUS / BENCH_MEMORY_RAYS
# override them (radius 5 with 8 rays, under 2 minutes, is the cheap-kernel case where the
# pipeline's own work weighs most). Prints peak RSS, wall time and the pipeline overhead of the
# AO phase, measured in the same run against two kernel times:
#   - the kernel's own time: its CPU time (the worker pool's, less encoding) over the threads,
#     what the kernel alone on idle cores would take: the honest comparison;
#   - the kernel's busy wall time (some block in the kernel), which the reader, writer and
#     encoding stretch by sharing the cores: an in-run figure that hides most of their cost.
# Exits 1 if peak RSS >= 512 MiB.
# BENCH_MEMORY_BIN=PATH runs another build's binary (to compare two builds on the same DEM).
# BENCH_MEMORY_ODD=1 renders the window of the first SIZE-1 rows and columns instead: an odd
# size, whose overview tiles the writer makes from strips of the base (decoded from the tile
# store, or read from the staging file) as the blocks complete them (the overview feed,
# counted in the same budget; TERRAIN_AO_TIMINGS=1 prints which staging the render used).
#
# Temporary data (tile, VRT, output: a few GB at most) goes to a fresh directory under WORKDIR
# (default: a mktemp directory) and is removed at the end. Needs /usr/bin/python3 with numpy and
# osgeo (python3-gdal), and /usr/bin/time (Debian package `time`; installed if missing).
set -euo pipefail
cd "$(dirname "$0")/.."

BUDGET_MIB=512
SIZE=${BENCH_MEMORY_SIZE:-40000} # a multiple of TILE; smaller only for a quick trial of the script
TILE=4000
RADIUS=${BENCH_MEMORY_RADIUS:-30}
RAYS=${BENCH_MEMORY_RAYS:-20}
OUTSIZE=$SIZE
WINDOW=()
if [ "${BENCH_MEMORY_ODD:-0}" = 1 ]; then
  OUTSIZE=$((SIZE - 1))
  WINDOW=(--window 0 0 "$OUTSIZE" "$OUTSIZE")
fi

PY=/usr/bin/python3
"$PY" -c 'import numpy, osgeo.gdal' 2>/dev/null \
  || { echo "bench-memory: $PY needs numpy and osgeo (apt-get install python3-numpy python3-gdal)" >&2; exit 2; }

source scripts/setup.sh
[ -x /usr/bin/time ] || apt_install time

if [ $# -ge 1 ]; then
  mkdir -p "$1"
  WORK=$(mktemp -d "$1/bench-memory.XXXXXX")
else
  WORK=$(mktemp -d -t bench-memory.XXXXXX)
fi
watcher=""
cleanup() {
  [ -n "$watcher" ] && kill "$watcher" 2>/dev/null || true
  rm -rf "$WORK"
}
trap cleanup EXIT

# BENCH_MEMORY_BIN: another build's binary, to compare two builds on the same DEM.
if [ -n "${BENCH_MEMORY_BIN:-}" ]; then
  BIN=$BENCH_MEMORY_BIN
else
  cargo build --release --quiet
  BIN=$PWD/target/release/terrain-ao
fi

echo "bench-memory: building the ${SIZE} x ${SIZE} DEM in $WORK" >&2
"$PY" - "$WORK" "$SIZE" "$TILE" <<'EOF'
import math, os, sys
import numpy as np
from osgeo import gdal, osr

gdal.UseExceptions()
work, size, tile = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
n = size // tile
cell = 10.0
srs = osr.SpatialReference()
srs.ImportFromEPSG(32631)
wkt = srs.ExportToWkt()

# Periodic relief (integer frequencies over the tile), so the 10 x 10 mosaic is seamless.
rng = np.random.default_rng(42)
waves = [(1, 1, 400.0), (2, 3, 150.0)] + [
    (int(fx), int(fy), 60.0 / (1 + k)) for k, (fx, fy) in enumerate(rng.integers(3, 40, size=(8, 2)))
]
phases = rng.uniform(0, 2 * math.pi, size=len(waves))
path = os.path.join(work, "tile.tif")
ds = gdal.GetDriverByName("GTiff").Create(
    path, tile, tile, 1, gdal.GDT_Float32, ["TILED=YES", "BLOCKXSIZE=512", "BLOCKYSIZE=512"]
)
ds.SetGeoTransform((500000.0, cell, 0.0, 5000000.0, 0.0, -cell))
ds.SetProjection(wkt)
band = ds.GetRasterBand(1)
x = np.arange(tile) * (2 * math.pi / tile)
step = 500
for r0 in range(0, tile, step):
    y = (np.arange(r0, r0 + step) * (2 * math.pi / tile))[:, None]
    z = np.full((step, tile), 1000.0)
    for (fx, fy, amp), ph in zip(waves, phases):
        z += amp * np.sin(fx * x[None, :] + ph) * np.cos(fy * y + 0.5 * ph)
    band.WriteArray(z.astype(np.float32), 0, r0)
ds = None

sources = []
for j in range(n):
    for i in range(n):
        sources.append(
            f"""    <SimpleSource>
      <SourceFilename relativeToVRT="1">tile.tif</SourceFilename>
      <SourceBand>1</SourceBand>
      <SourceProperties RasterXSize="{tile}" RasterYSize="{tile}" DataType="Float32" BlockXSize="512" BlockYSize="512"/>
      <SrcRect xOff="0" yOff="0" xSize="{tile}" ySize="{tile}"/>
      <DstRect xOff="{i * tile}" yOff="{j * tile}" xSize="{tile}" ySize="{tile}"/>
    </SimpleSource>"""
        )
srs_xml = wkt.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
vrt = f"""<VRTDataset rasterXSize="{size}" rasterYSize="{size}">
  <SRS dataAxisToSRSAxisMapping="1,2">{srs_xml}</SRS>
  <GeoTransform>500000.0, {cell}, 0.0, 5000000.0, 0.0, {-cell}</GeoTransform>
  <VRTRasterBand dataType="Float32" band="1">
{chr(10).join(sources)}
  </VRTRasterBand>
</VRTDataset>
"""
with open(os.path.join(work, "big.vrt"), "w") as f:
    f.write(vrt)
v = gdal.Open(os.path.join(work, "big.vrt"))
assert (v.RasterXSize, v.RasterYSize) == (size, size), (v.RasterXSize, v.RasterYSize)
EOF

OUT=$WORK/out.tif
# Watch for the COG phase: the COG driver's files (OUT.partial.cog.tif*) appear when the AO
# phase is over.
now() { date +%s.%N; }
(
  while :; do
    if compgen -G "$OUT.partial.cog.tif*" >/dev/null || [ -e "$OUT" ]; then
      now >"$WORK/cog_start"
      break
    fi
    sleep 0.2
  done
) &
watcher=$!

echo "bench-memory: terrain-ao ao big.vrt out.tif --memory $BUDGET_MIB --radius $RADIUS --rays $RAYS ${WINDOW[*]}" >&2
t0=$(now)
set +e
/usr/bin/time -v -o "$WORK/time.txt" \
  "$BIN" ao "$WORK/big.vrt" "$OUT" --memory "$BUDGET_MIB" --radius "$RADIUS" --rays "$RAYS" "${WINDOW[@]}" 2>"$WORK/stderr.txt"
rc=$?
set -e
kill "$watcher" 2>/dev/null || true # still watching if the render failed before the COG
wait "$watcher" 2>/dev/null || true
watcher=""
cat "$WORK/stderr.txt" >&2
if [ $rc -ne 0 ]; then
  echo "bench-memory: terrain-ao failed (exit $rc)" >&2
  exit 1
fi
gdalinfo "$OUT" | grep -q "Size is $OUTSIZE, $OUTSIZE" \
  || { echo "bench-memory: $OUT is not $OUTSIZE x $OUTSIZE" >&2; exit 1; }

rss_kb=$(sed -n 's/^[[:space:]]*Maximum resident set size (kbytes): //p' "$WORK/time.txt")
wall_txt=$(sed -n 's/^[[:space:]]*Elapsed (wall clock) time (h:mm:ss or m:ss): //p' "$WORK/time.txt")
summary=$(grep '^wrote ' "$WORK/stderr.txt" | tail -1)
total=$(sed -n 's/.* in \([0-9.]*\) s; kernel .*/\1/p' <<<"$summary")
kernel=$(sed -n 's/.*; kernel \([0-9.]*\) s busy.*/\1/p' <<<"$summary")
kcpu=$(sed -n 's/.* s busy, \([0-9.]*\) CPU-s on .*/\1/p' <<<"$summary")
threads=$(sed -n 's/.* CPU-s on \([0-9]*\) threads.*/\1/p' <<<"$summary")
encode=$(sed -n 's/.*, encoding \([0-9.]*\) CPU-s.*/\1/p' <<<"$summary")
rate=$(sed -n 's/.*(\([0-9.]*\) G samples\/s).*/\1/p' <<<"$summary")
reader=$(sed -n 's/.*; reader \([0-9.]*\) CPU-s.*/\1/p' <<<"$summary")
writer=$(sed -n 's/.*, writer \([0-9.]*\) CPU-s.*/\1/p' <<<"$summary")
ao_wall=$(awk -v a="$t0" -v b="$(cat "$WORK/cog_start" 2>/dev/null || echo 0)" \
  'BEGIN { if (b > a) printf "%.2f", b - a; else print "" }')

awk -v rss="$rss_kb" -v wall="$wall_txt" -v total="$total" -v kernel="$kernel" \
  -v rate="$rate" -v ao="$ao_wall" -v reader="$reader" -v writer="$writer" -v budget="$BUDGET_MIB" -v size="$OUTSIZE" \
  -v kcpu="$kcpu" -v threads="$threads" -v encode="$encode" -v radius="$RADIUS" -v rays="$RAYS" '
function secs(t,   n, p, s, i) {
  n = split(t, p, ":"); s = 0
  for (i = 1; i <= n; i++) s = s * 60 + p[i]
  return s
}
BEGIN {
  w = secs(wall)
  printf "DEM:                  %d x %d float32 (%.2f G cells), VRT of %d tiles; radius %s, %s rays\n", size, size, size * size / 1e9, (size / 4000) ^ 2, radius, rays
  printf "peak RSS:             %.1f MiB (budget %d MiB)\n", rss / 1024, budget
  printf "wall time:            %.2f s (/usr/bin/time)\n", w
  printf "summary total:        %.2f s (AO phase + COG phase)\n", total
  own = (kcpu != "" && threads > 0) ? kcpu / threads : 0
  if (own > 0) printf "kernel CPU:           %.2f CPU-s on %d threads = %.2f s of kernel on its own\n", kcpu, threads, own
  printf "kernel busy wall:     %.2f s (%s G samples/s)\n", kernel, rate
  if (reader != "") printf "reader, encoding, writer: %s, %s, %s CPU-s (AO phase)\n", reader, encode, writer
  if (ao != "") {
    printf "AO phase wall:        %.2f s\n", ao
    printf "COG phase wall:       %.2f s\n", w - ao
    if (own > 0) printf "AO pipeline overhead: %.2f s = %.1f %% over the kernel on its own (AO phase wall / kernel CPU per thread)\n", ao - own, 100 * (ao - own) / own
    printf "  in-run busy figure:  %.1f %% over the kernel busy wall (AO phase wall - busy)\n", 100 * (ao - kernel) / kernel
  } else {
    print "AO phase wall:        (COG phase start not observed)"
  }
  if (own > 0) printf "whole-run overhead:   %.1f %% over the kernel on its own (summary total, COG included)\n", 100 * (total - own) / own
}'

rss_mib=$((rss_kb / 1024))
if [ "$rss_kb" -ge $((BUDGET_MIB * 1024)) ]; then
  echo "bench-memory: FAIL: peak RSS ${rss_mib} MiB >= ${BUDGET_MIB} MiB" >&2
  exit 1
fi
echo "bench-memory: OK: peak RSS ${rss_mib} MiB < ${BUDGET_MIB} MiB" >&2
