#!/usr/bin/env bash
# Regenerates the shipped demo recordings bit for bit: the small test world (one
# intersection), seed 1, into bags/demo_drive, bags/demo_flight, bags/demo_uav_cloud
# (MCAP bag folders) and bags/demo_truth (their ground truth), and the README pictures.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}"
cargo build --release --workspace --all-targets  # as the tests build it: one feature set, one binary
tjy="$CARGO_TARGET_DIR/release/tjy"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$tjy" world generate --preset small --seed 1 --out "$tmp/world"
rm -rf bags/demo_drive bags/demo_flight bags/demo_uav_cloud bags/demo_truth
mkdir -p bags docs/img
mv "$tmp/world/drive" bags/demo_drive
mv "$tmp/world/flight" bags/demo_flight
if [ -d "$tmp/world/uav_cloud" ]; then mv "$tmp/world/uav_cloud" bags/demo_uav_cloud; fi
mv "$tmp/world/truth" bags/demo_truth
"$tjy" world preview bags/demo_truth --out docs/img/demo_drive_top.png --resolution 0.15
"$tjy" world image bags/demo_flight --index 30 --out docs/img/demo_uav_oblique.png --width 640
du -sh bags/demo_* docs/img/*
