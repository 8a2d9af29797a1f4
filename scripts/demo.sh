#!/usr/bin/env bash
# Sets up (GDAL if missing), builds, and renders the bundled sample DEM
# (data/bigtujunga_30m.tif, SRTM 30 m, San Gabriel Mountains) to sample-ao.tif and a PNG.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --release --quiet
out=${1:-sample-ao.tif}
./target/release/terrain-ao ao data/bigtujunga_30m.tif "$out"
gdal_translate -q -of PNG -b 1 -b mask -colorinterp_2 alpha "$out" "${out%.tif}.png"
rm -f "${out%.tif}.png.aux.xml"
echo "rendered $out and ${out%.tif}.png"
