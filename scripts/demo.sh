#!/usr/bin/env bash
# The demo: what runs end to end today. Shows the shipped test-world recordings, replays
# the drive through a launched graph over iceoryx2 while measuring its topics, streams
# synthetic PointCloud2 between processes over iceoryx2 and DDS, then measures both
# transports and the CDR codec. (The road pipeline on the shipped bags takes over as its
# nodes land.)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}"
cargo build --release --workspace --all-targets  # the build the tests use: built once
tjy="$CARGO_TARGET_DIR/release/tjy"

echo "== the shipped recordings"
for b in bags/demo_drive bags/demo_flight bags/demo_uav_cloud; do
  [ -d "$b" ] && "$tjy" bag info "$b"
done

echo "== replaying the demo drive through lidar_ingest in a launched graph (iceoryx2)"
export TJY_SHM_DOMAIN="tjy_demo_$$"
rm -rf out/demo_lidar
mkdir -p out
"$tjy" launch launch_configs/demo_replay.launch.yaml &
launch_pid=$!
sleep 1
"$tjy" topic hz /ips2/scan/rear --type sensor_msgs/msg/LaserScan --transport iceoryx2 --duration 6 --json
"$tjy" topic hz /ips2/imu --type sensor_msgs/msg/Imu --transport iceoryx2 --duration 4 --json
sleep 9  # the rest of the 15 s drive, then lidar_ingest flushes its last tile
kill -TERM "$launch_pid" 2>/dev/null || true
wait "$launch_pid" || true
echo "== the georeferenced tiles lidar_ingest published (recorded)"
"$tjy" bag info out/demo_lidar
echo "== the same drive georeferenced offline (the same core) into a LAS file"
"$tjy" ingest --drive bags/demo_drive --map-origin 31.2865,121.215,4.0 --out out/demo_lidar.las

for transport in iceoryx2 dds; do
  echo "== 5 clouds of 100k points over $transport"
  "$tjy" topic echo /demo/cloud --transport "$transport" --count 5 --json --timeout 30 &
  echo_pid=$!
  sleep 0.5
  "$tjy" topic pub-test-cloud /demo/cloud --points 100000 --rate 10 --count 5 --transport "$transport"
  wait "$echo_pid"
done

echo "== transport benchmarks (1M points = 16 MB per cloud)"
"$tjy" bench transport --backend iceoryx2 --points 1000000 --rate 100 --seconds 3 --json
"$tjy" bench transport --backend dds --points 1000000 --rate 10 --seconds 5 --json
echo "== CDR codec"
"$tjy" bench cdr --points 1000000 --json
