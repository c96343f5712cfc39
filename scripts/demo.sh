#!/usr/bin/env bash
# The demo: what runs end to end today. Streams synthetic PointCloud2 between two
# processes over iceoryx2 (zero-copy) and over DDS, echoing them as JSON, then measures
# both transports and the CDR codec. (The road pipeline on the shipped bags replaces
# this as its nodes land.)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}"
cargo build --release -p tjy
tjy="$CARGO_TARGET_DIR/release/tjy"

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
