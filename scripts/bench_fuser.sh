#!/usr/bin/env bash
# Fuser benchmark (BENCHMARKS.md "fuser beside Open3D and small_gicp"): tjy fuse beside
# Open3D (FPFH + RANSAC + point-to-plane ICP) and Python small_gicp on the test-world pair
# (the demo bags), the 3DMatch pair and the small_gicp pair, same run, same points. The
# peers go into the bench venv outside the clone (Open3D's wheel needs libusb-1.0).
#
#   scripts/bench_fuser.sh [OUTDIR] [REPEAT]     (default out/bench_fuser, 5)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}"
out="${1:-out/bench_fuser}"
source scripts/bench_venv.sh "open3d==0.20.0" small_gicp numpy
mkdir -p "$out"
cargo build --release --workspace --bin tjy
OMP_NUM_THREADS=2 "$venv/bin/python" scripts/bench_fuser_peers.py "$CARGO_TARGET_DIR/release/tjy" "$out" \
  --repeat "${2:-5}" | tee "$out/results.jsonl"
