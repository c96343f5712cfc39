#!/usr/bin/env bash
# The demo: the whole road pipeline on the shipped test-world recordings. Replays the
# IP-S2 drive (bags/demo_drive) and the UAV survey cloud (bags/demo_uav_cloud) through
# the graph of launch_configs/demo.launch.yaml over iceoryx2:
#   lidar_ingest → tjy_segmenter → fuser → reconstructor
# and writes out/: the fused labelled cloud (fused.ply, fused.las), the registration
# report, the meshes (road/markings/buildings/vegetation/poles .obj + .mtl, scene.glb),
# assets.json, centerlines.json, report.json, a bag of every topic (out/bag) and
# report.html (the page to open), checked against the test world's truth.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}"
cargo build --release -p tjy
tjy="$CARGO_TARGET_DIR/release/tjy"

# This run's outputs only (out/ may hold other work).
mkdir -p out
rm -rf out/bag
for f in fused.ply fused.las fuser_report.json road.obj road.mtl markings.obj markings.mtl \
  buildings.obj buildings.mtl vegetation.obj vegetation.mtl poles.obj poles.mtl scene.glb \
  assets.json centerlines.json report.json report.html launch.json; do
  rm -f "out/$f"
done

# Shared-memory names of this run (a crashed earlier run cannot collide with it).
export TJY_SHM_DOMAIN="tjy_demo_$$"
start=$(date +%s)
"$tjy" launch launch_configs/demo.launch.yaml --json > out/launch.json
echo "== graph finished in $(( $(date +%s) - start )) s"
"$tjy" bag info out/bag
"$tjy" report --dir out --truth bags/demo_truth
echo "== open out/report.html"
