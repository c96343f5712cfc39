#!/usr/bin/env bash
# The soak (issue 9; not part of CI): launch_configs/soak.launch.yaml, live mode for about
# 30 minutes of wall time, with the resident memory (RSS) of every process of the graph
# sampled every 5 s. Afterwards it checks that nothing sent on a reliable topic was lost
# (every raw IP-S2 message drive_sim sent is in the bag; every tile lidar_ingest published
# was labelled and reached the fuser) and writes out/soak/soak.json (per process: RSS at
# start, after warm-up, peak and at the end; message counts; lags) and rss.csv.
#   scripts/soak.sh            # SOAK_LAUNCH=other.launch.yaml to soak another graph
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}"
cargo build --release -p tjy
tjy="$CARGO_TARGET_DIR/release/tjy"
launch="${SOAK_LAUNCH:-launch_configs/soak.launch.yaml}"
out=out/soak
rm -rf "$out"
mkdir -p "$out"
export TJY_SHM_DOMAIN="tjy_soak_$$"
start=$(date +%s)
RUST_LOG="${RUST_LOG:-info,ros2_client=warn,rustdds=warn}" "$tjy" launch "$launch" --json > "$out/launch.json" 2> "$out/launch.log" &
pid=$!
python3 scripts/rss_sampler.py "$pid" "$out/rss.csv" 5 &
sampler=$!
status=0
wait "$pid" || status=$?
wait "$sampler" || true
echo "== graph finished in $(( $(date +%s) - start )) s (exit $status)"
"$tjy" bag info "$out/bag" --json > "$out/bag_info.json"
"$tjy" report --dir "$out" --json > "$out/report_summary.json"
py=python3; [ -x .venv/bin/python ] && py=.venv/bin/python
"$py" scripts/rss_sampler.py --summarize "$out"
exit "$status"
