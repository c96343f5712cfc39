#!/usr/bin/env bash
# Ouster capture decoding beside the Ouster SDK, on the same capture, runs alternating:
# the real OS-0-32 capture of shared/data/bags/ouster repeated as FRAMES rotations (new
# frame ids, the IMU packets left out), then per run `tjy ingest CAPTURE --json` (decode,
# x/y/z, one cloud per frame with its attributes, dropped) and the SDK's
# open_source + XYZLut over every frame (scripts/../nodes/cloud/tests/peers venv,
# .venv-ouster, made by scripts/setup_peers.sh), /usr/bin/time around each.
#
#   scripts/bench_ouster.sh [RUNS] [FRAMES]     (default 5 runs, 300 frames)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
runs="${1:-5}"
frames="${2:-300}"
source scripts/tjy_bin.sh
data="${TJY_DATA:-$(cd .. && pwd)/shared/data}/bags/ouster"
py=".venv-ouster/bin/python"
[[ -x "$py" ]] || scripts/setup_peers.sh >/dev/null
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
python3 - "$data/OS-0-32-U1_v2.2.0_1024x10.pcap" "$tmp/big.pcap" "$frames" <<'PY'
import struct, sys
d = open(sys.argv[1], "rb").read()
out, off, recs = bytearray(d[:24]), 24, []
while off < len(d):
    ts, tu, incl, _ = struct.unpack("<IIII", d[off:off + 16])
    recs.append((ts, tu, d[off + 16:off + 16 + incl]))
    off += 16 + incl
for k in range(int(sys.argv[3])):
    for ts, tu, p in recs:
        if struct.unpack(">H", p[36:38])[0] != 7502:
            continue
        q = bytearray(p)
        struct.pack_into("<H", q, 44, (1453 + k) & 0xFFFF)  # the packet header's frame id
        struct.pack_into(">H", q, 40, 0)  # no UDP checksum
        us = tu + k * 100_000
        out += struct.pack("<IIII", ts + us // 1_000_000, us % 1_000_000, len(q), len(q)) + q
open(sys.argv[2], "wb").write(out)
PY
cp "$data/OS-0-32-U1_v2.2.0_1024x10.json" "$tmp/big.json"
cat > "$tmp/sdk.py" <<'PY'
import sys, warnings
warnings.simplefilter("ignore")
import ouster.sdk as osdk
from ouster.sdk import core
src = osdk.open_source(sys.argv[1], meta=[sys.argv[2]])
lut = core.XYZLut(src.sensor_info[0])
n = 0
for fs in src:
    lut(list(fs)[0].field("RANGE"))
    n += 1
print(n)
PY
results="$tmp/results.tsv"
for r in $(seq 1 "$runs"); do
    /usr/bin/time -f "%e %M" -o "$tmp/t" "$TJY" ingest "$tmp/big.pcap" --json > "$tmp/ours.json"
    printf 'ours\t%s\n' "$(cat "$tmp/t")" >> "$results"
    /usr/bin/time -f "%e %M" -o "$tmp/t" "$py" "$tmp/sdk.py" "$tmp/big.pcap" "$tmp/big.json" > "$tmp/sdk.out"
    printf 'ouster-sdk\t%s\n' "$(cat "$tmp/t")" >> "$results"
    tail -n 2 "$results"
done
python3 - "$results" "$tmp/ours.json" "$tmp/sdk.out" <<'PY'
import json, statistics, sys
rows = [l.split() for l in open(sys.argv[1]) if l.strip()]
ours = json.load(open(sys.argv[2]))
print(f"frames: ours {ours['inputs'][0]['ouster']['frames']}, sdk {open(sys.argv[3]).read().strip()}; pixels {ours['points']}")
for who in ("ours", "ouster-sdk"):
    t = statistics.median(float(r[1]) for r in rows if r[0] == who)
    m = statistics.median(float(r[2]) for r in rows if r[0] == who) / 1024
    print(f"{who}\tmedian {t:.2f} s\t{ours['points'] / t / 1e6:.1f} M pixels/s\tpeak RSS {m:.0f} MB")
PY
