#!/usr/bin/env bash
# Builds the man pages from the clap definitions into target/man (or DIR): terrain-ao.1 and one
# page per command (terrain-ao-ao.1, ...). Read one with `man -l target/man/terrain-ao-ao.1`;
# install with `install -m 644 target/man/*.1 /usr/local/share/man/man1/`.
set -euo pipefail
cd "$(dirname "$0")/.."
dir=${1:-target/man}
cargo build --release --quiet
target/release/terrain-ao man "$dir"
ls "$dir"/*.1
