#!/usr/bin/env bash
# Road-surface benchmark (BENCHMARKS.md "reconstructor"): the Figure 18 voxel sweep, then
# this crate's height-field screened Poisson beside Open3D Poisson (depth 9) and pymeshlab
# screened Poisson (depth 9) on the same 12 cm road points of the demo drive, all scored
# against the analytic road. Peers go into a bench venv outside the clone (Open3D's
# wheel needs libusb-1.0 from Debian).
#
#   scripts/bench_surface.sh [OUTDIR]     (default out/bench_surface)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}"
out="${1:-out/bench_surface}"
source scripts/bench_venv.sh "open3d==0.20.0" "pymeshlab>=2023.12" "matplotlib>=3.8" numpy
mkdir -p "$out"
cargo build --release -p tjy_reconstructor --example surface_bench
bench="$CARGO_TARGET_DIR/release/examples/surface_bench"
"$bench" "$out" | tee "$out/ours.jsonl"
"$venv/bin/python" scripts/bench_poisson.py "$out" | tee "$out/peers.jsonl"
"$bench" "$out" "$out/open3d_poisson_d9.obj" "$out/pymeshlab_spsr_d9.obj" | tee "$out/scores.jsonl"
"$venv/bin/python" scripts/plot_csv.py "$out/fig18_voxel_sweep.csv" voxel_m mean_mm,p95_mm,truth_rmse_mm \
  "$out/fig18_voxel_sweep.png" "road surface error vs voxel size (demo drive)"
