#!/usr/bin/env bash
# Installs what terrain-ao needs to build and test on Debian/Ubuntu, only if it is missing:
# GDAL's development files and tools (libgdal-dev, gdal-bin), python3-gdal (the COG validator
# used by the tests) and pkg-config. Needs root or sudo for apt-get. Rust (cargo >= 1.89) must
# already be installed (rustup); this script checks for it.
set -euo pipefail

need=()
command -v pkg-config >/dev/null 2>&1 || need+=(pkg-config)
pkg-config --exists gdal 2>/dev/null || need+=(libgdal-dev)
command -v gdalinfo >/dev/null 2>&1 || need+=(gdal-bin)
[ -f /usr/share/doc/python3-gdal/examples/validate_cloud_optimized_geotiff.py ] \
  || [ -f /usr/lib/python3/dist-packages/osgeo_utils/samples/validate_cloud_optimized_geotiff.py ] \
  || need+=(python3-gdal)

# apt_install PKG...: installs Debian packages (as root, or through sudo), quietly. Scripts
# that source this file use it for their own extra tools.
apt_install() {
  echo "setup: installing $*" >&2
  local sudo=""
  if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null 2>&1 || { echo "setup: need root or sudo to apt-get install $*" >&2; exit 1; }
    sudo="sudo"
  fi
  export DEBIAN_FRONTEND=noninteractive
  $sudo apt-get update -qq
  $sudo apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

if [ ${#need[@]} -gt 0 ]; then
  apt_install "${need[@]}"
fi

if ! command -v cargo >/dev/null 2>&1; then
  [ -x "$HOME/.cargo/bin/cargo" ] && export PATH="$HOME/.cargo/bin:$PATH"
fi
command -v cargo >/dev/null 2>&1 || { echo "setup: cargo not found; install Rust >= 1.89 with rustup" >&2; exit 1; }
