#!/usr/bin/env bash
# Seeds each fuzz corpus (fuzz/corpus/TARGET, gitignored) with small real files and
# slices of larger ones from the shared data, plus tiny complete files written by
# `tjy ingest`. Usage: fuzz/seed.sh [DATA_DIR] (default: the first shared/data above).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
data="${1:-${TJY_DATA:-}}"
if [[ -z "$data" ]]; then
  d="$here"
  while [[ "$d" != / && ! -f "$d/shared/data/README.md" ]]; do d="$(dirname "$d")"; done
  data="$d/shared/data"
fi
max=4096
seed() { # target file...
  local t="$1"; shift
  mkdir -p "$here/corpus/$t"
  for f in "$@"; do
    local name; name="$(basename "$f")"
    head -c "$max" "$f" >"$here/corpus/$t/$name.head"
  done
}
seed las "$data"/las/*/*.la? "$data"/las/pdal/las/*.las
seed pcd "$data"/pcd/pcl/*.pcd "$data"/pcd/isprs-terrain/samp1*.pcd "$data"/las/pdal/pcd/*.pcd
seed ply "$data"/registration/small_gicp/*.ply
seed npy "$data"/semantickitti/*/*.npy "$data"/registration/3dmatch/*.npy
mkdir -p "$here/corpus/kitti"
for f in "$data"/kitti/velodyne/*.bin "$data"/semantickitti/raw/velodyne/*.bin; do
  { printf '\001'; head -c 1600 "$f"; } >"$here/corpus/kitti/$(basename "$f").seed"
done
# Tiny complete files (50 points) in every format and encoding the writers produce.
tjy="${TJY:-${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}/release/tjy}"
if [[ -x "$tjy" ]]; then
  src="$data/semantickitti/raw/velodyne/000000.bin"
  mkdir -p "$here/corpus/laz"
  for ext in las laz pcd ply; do
    "$tjy" ingest "$src" --out "$here/corpus/$ext/tiny.$ext" >/dev/null
  done
  "$tjy" ingest "$src" --ascii --out "$here/corpus/pcd/tiny_ascii.pcd" >/dev/null
  "$tjy" ingest "$src" --ascii --out "$here/corpus/ply/tiny_ascii.ply" >/dev/null
  mv "$here/corpus/laz/tiny.laz" "$here/corpus/las/tiny.laz" && rmdir "$here/corpus/laz"
fi
