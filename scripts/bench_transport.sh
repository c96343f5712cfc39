#!/usr/bin/env bash
# Transport sweep for BENCHMARKS.md: PointCloud2 of 10k, 100k, 1M and 4M points
# (16 bytes/point) on each backend, publisher and subscriber in two processes
# (threads for inproc). Prints one JSON line per run.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}"
cargo build --release -p tjy >&2
tjy="$CARGO_TARGET_DIR/release/tjy"
seconds="${SECONDS_PER_RUN:-5}"
for points in 10000 100000 1000000 4000000; do
  for backend in iceoryx2 inproc dds; do
    rate=100
    [[ "$backend" == dds ]] && rate=10
    # DDS carries ~160-300 MB/s here: 64 MB clouds at 10 Hz would only measure the backlog.
    [[ "$backend" == dds && "$points" == 4000000 ]] && rate=2
    "$tjy" bench transport --backend "$backend" --points "$points" --rate "$rate" --seconds "$seconds" --json 2>/dev/null \
      || echo "{\"backend\":\"$backend\",\"points\":$points,\"error\":\"run failed\"}"
  done
done
