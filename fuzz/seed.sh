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
# Ouster captures for the fuzz target's small sensor (8 beams, 32 columns, 4 per packet):
# one whole frame per profile (the first byte picks it), one of them in IPv4 fragments,
# and the real capture's metadata (first byte with bit 7 set).
mkdir -p "$here/corpus/ouster"
{ printf '\200'; cat "$data/bags/ouster/OS-0-32-U1_v2.2.0_1024x10.json"; } >"$here/corpus/ouster/meta.seed"
python3 - "$here/corpus/ouster" <<'PY'
import random, struct, sys
out = sys.argv[1]
rng = random.Random(1)
# (packet header, column header, column footer, pixel bytes, packet footer) per profile.
layouts = [(0, 16, 4, 12, 0), (32, 12, 0, 12, 32), (32, 12, 0, 16, 32), (32, 12, 0, 4, 32), (32, 12, 0, 8, 32)]

def udp(payload, ident, frag=None):
    eth = b"\0" * 12 + b"\x08\x00"
    body = struct.pack(">HHHH", 7502, 7502, 8 + len(payload), 0) + payload
    pieces = [(0, body)] if frag is None else [(o, body[o:o + frag]) for o in range(0, len(body), frag)]
    frames = []
    for o, part in pieces:
        more = 0x2000 if o + len(part) < len(body) else 0
        ip = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(part), ident, more | (o // 8), 64, 17, 0, b"\x7f\0\0\1", b"\x7f\0\0\1")
        frames.append(eth + ip + part)
    return frames

for p, (ph, ch, cf, px, pf) in enumerate(layouts):
    for frag in ([None, 160] if p == 2 else [None]):
        recs = b""
        for k in range(8):
            pkt = bytearray(ph)
            if ph:
                struct.pack_into("<HH", pkt, 0, 1, 1)
            for c in range(4):
                mid = 4 * k + c
                col = bytearray(struct.pack("<QH", 1000 * mid, mid))
                col += struct.pack("<HI", 1, 0) if p == 0 else struct.pack("<H", 1)
                col += bytes(rng.randrange(256) for _ in range(8 * px))
                col += b"\xff" * cf
                pkt += col
            pkt += b"\0" * pf
            for f in udp(bytes(pkt), k + 1, frag):
                recs += struct.pack("<IIII", 1, k, len(f), len(f)) + f
        head = struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 1)
        name = f"profile{p}" + ("_frag" if frag else "")
        open(f"{out}/{name}.seed", "wb").write(bytes([p]) + head + recs)
PY
# ROS 1 bags (the first byte 0xff: the input as it is, magic line included): small bags
# written by the independent `rosbags` writer in each chunk compression (when the peer
# venv exists), and the head of the real ouster-ros bag.
mkdir -p "$here/corpus/ros1"
{ printf '\377'; head -c "$max" "$data/bags/ouster/512x10_raw.bag"; } >"$here/corpus/ros1/ouster.head"
py="$here/../.venv/bin/python"
if [[ -x "$py" ]]; then
  "$py" - "$here/corpus/ros1" <<'PY'
import sys
from pathlib import Path
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_typestore
ts = get_typestore(Stores.ROS1_NOETIC)
String = ts.types['std_msgs/msg/String']
out = Path(sys.argv[1])
for name, fmt in [('none', None), ('bz2', Writer.CompressionFormat.BZ2), ('lz4', Writer.CompressionFormat.LZ4)]:
    tmp = out / f'{name}.tmp'
    tmp.unlink(missing_ok=True)
    w = Writer(tmp)
    if fmt is not None:
        w.set_compression(fmt)
    w.chunk_threshold = 64
    w.open()
    a = w.add_connection('/a', String.__msgtype__, typestore=ts)
    b = w.add_connection('/b', String.__msgtype__, typestore=ts)
    for i in range(6):
        w.write(a if i % 2 else b, 10**9 * i + 7, ts.serialize_ros1(String(data=f'm{i}'), a.msgtype))
    w.close()
    (out / f'{name}.bag.seed').write_bytes(b'\xff' + tmp.read_bytes())
    tmp.unlink()
PY
fi
# ROS 1 messages for the transcoder (the first byte picks the definition: 0 test_pkg/All,
# 1 sensor_msgs/PointCloud2, 2 visualization_msgs/Marker, 3 test_pkg/Deep; see
# fuzz_targets/ros1_cdr.rs).
mkdir -p "$here/corpus/ros1_cdr"
python3 - "$here/corpus/ros1_cdr" <<'PY'
import struct, sys
out = sys.argv[1]
def s(t): return struct.pack('<I', len(t)) + t
hdr = struct.pack('<III', 7, 100, 5) + s(b'map')
inner = lambda k: bytes([k]) + struct.pack('<d', k / 2) + s(b'in%d' % k)
all_ = (hdr + b'\xfe\xc8\x01' + struct.pack('<hQfd', -3, 2**63, 1.5, -2.0) + struct.pack('<IIii', 9, 10, -1, 11)
        + s(b'odd') + struct.pack('<3d', 1, 2, 3) + struct.pack('<I', 3) + b'\x01\x02\x03'
        + struct.pack('<I', 2) + s(b'') + s(b'xyz') + struct.pack('<I', 1) + inner(4) + inner(0) + inner(1)
        + struct.pack('<I', 2) + struct.pack('<ii', 5, -5))
fields = b''.join(s(n) + struct.pack('<IBI', 4 * k, 7, 1) for k, n in enumerate([b'x', b'y', b'z']))
pc = hdr + struct.pack('<II', 1, 2) + struct.pack('<I', 3) + fields + b'\x00' + struct.pack('<II', 12, 24) + struct.pack('<I', 24) + bytes(range(24)) + b'\x01'
deep = struct.pack('<I', 1) + struct.pack('<I', 1) + struct.pack('<I', 2) + s(b'a') + s(b'bc') + b'\x03' + struct.pack('<d', 0.25)
marker = (hdr + s(b'ns') + struct.pack('<iii', 3, 2, 0) + struct.pack('<7d', 1, 2, 3, 0, 0, 0, 1) + struct.pack('<3d', 1, 1, 1)
          + struct.pack('<4f', 1, 0, 0, 1) + struct.pack('<ii', 1, 0) + b'\x01' + struct.pack('<I', 2) + struct.pack('<6d', 0, 0, 0, 1, 1, 1)
          + struct.pack('<I', 1) + struct.pack('<4f', 0, 1, 0, 1) + s(b'hello') + s(b'package://m.dae') + b'\x00')
for k, (name, body) in enumerate([('all', all_), ('pointcloud2', pc), ('marker', marker), ('deep', deep)]):
    open(f'{out}/{name}.seed', 'wb').write(bytes([k]) + body)
PY
