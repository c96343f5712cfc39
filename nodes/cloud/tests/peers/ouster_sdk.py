"""The Ouster SDK (ouster-sdk from PyPI) as the independent peer of tjy_cloud::io::ouster.

    ouster_sdk.py decode CAPTURE META OUT.json
        Every frame the SDK reads from the capture (a pcap, or a ROS 1 bag of ouster-ros
        packets with META "-": its metadata topic): frame id, per-column timestamps and
        status, the channels row-major (beam × column), and x, y, z per pixel from the
        SDK's XYZLut (first return; second too for a dual profile).

    ouster_sdk.py reencode CAPTURE META PROFILE OUT.pcap OUT.json [--mtu N] [--sll]
        The capture's first frame re-encoded by the SDK into another lidar profile
        (frame_to_packets), written as a pcap with the SDK's recorder, and its metadata
        in the SDK's (nested) JSON layout. With --mtu the pcap is then rewritten with
        every IPv4 datagram cut into fragments of at most N bytes (the last two of each
        datagram swapped, as a switch may deliver them), to test reassembly.
"""

import json
import struct
import sys
import warnings

import numpy as np

warnings.simplefilter("ignore")
import ouster.sdk as osdk  # noqa: E402
from ouster.sdk import core, pcap  # noqa: E402

CHANNELS = ["RANGE", "REFLECTIVITY", "SIGNAL", "NEAR_IR", "RANGE2", "REFLECTIVITY2", "SIGNAL2"]


def frames(capture, meta):
    # meta "-": the source carries its own (a ROS 1 bag of ouster-ros has a metadata topic).
    src = osdk.open_source(capture) if meta == "-" else osdk.open_source(capture, meta=[meta])
    info = src.sensor_info[0]
    lut = core.XYZLut(info)
    for fs in src:
        scan = list(fs)[0]
        if scan is None:
            continue
        yield info, lut, scan


def decode(capture, meta, out):
    result = []
    for info, lut, scan in frames(capture, meta):
        f = {
            "frame_id": int(scan.frame_id),
            "profile": str(info.format.udp_profile_lidar).split(".")[-1],
            "complete": bool(scan.complete()),
            "width": int(scan.w),
            "height": int(scan.h),
            "timestamp": [int(t) for t in scan.timestamp],
            "status": [int(s) & 1 for s in scan.status],
        }
        for c in CHANNELS:
            if scan.has_field(c):
                f[c] = scan.field(c).astype(np.int64).ravel().tolist()
        f["xyz"] = lut(scan.field("RANGE")).reshape(-1, 3).tolist()
        if scan.has_field("RANGE2"):
            f["xyz2"] = lut(scan.field("RANGE2")).reshape(-1, 3).tolist()
        result.append(f)
    with open(out, "w") as fh:
        json.dump(result, fh)


def reencode(capture, meta, profile, out_pcap, out_meta, mtu=None, sll=False):
    info, _, scan = next(frames(capture, meta))
    new = core.SensorInfo(info.to_json_string())
    new.format.udp_profile_lidar = getattr(core.UDPProfileLidar, profile)
    frame = core.LidarFrame(new)
    for c in frame.fields:
        if scan.has_field(c):
            dst = frame.field(c)
            dst[:] = np.minimum(scan.field(c), np.iinfo(dst.dtype).max)
    frame.timestamp[:] = scan.timestamp
    frame.measurement_id[:] = scan.measurement_id
    frame.status[:] = scan.status
    frame.frame_id = scan.frame_id
    packets = core.frame_to_packets(frame, core.PacketFormat(new), new.init_id, int(new.sn))
    pcap.record(packets, out_pcap, use_sll_encapsulation=sll)
    with open(out_meta, "w") as fh:
        fh.write(new.to_json_string())
    if mtu:
        fragment(out_pcap, mtu)


def fragment(path, mtu):
    """Rewrites an Ethernet/IPv4 pcap with each datagram cut into IPv4 fragments."""
    data = open(path, "rb").read()
    out = bytearray(data[:24])
    (link,) = struct.unpack("<I", data[20:24])
    link_len = {1: 14, 113: 16}[link]
    off = 24
    ident = 1
    while off < len(data):
        ts, tu, incl, _ = struct.unpack("<IIII", data[off:off + 16])
        pkt = data[off + 16:off + 16 + incl]
        off += 16 + incl
        head, ip = pkt[:link_len], pkt[link_len:]
        ihl = (ip[0] & 15) * 4
        body = ip[ihl:]
        step = (mtu - ihl) // 8 * 8
        pieces = []
        for start in range(0, len(body), step):
            part = body[start:start + step]
            more = start + step < len(body)
            hdr = bytearray(ip[:ihl])
            struct.pack_into(">H", hdr, 2, ihl + len(part))
            struct.pack_into(">H", hdr, 4, ident & 0xFFFF)
            struct.pack_into(">H", hdr, 6, (0x2000 if more else 0) | (start // 8))
            struct.pack_into(">H", hdr, 10, 0)
            s = sum(struct.unpack(f">{ihl // 2}H", bytes(hdr)))
            while s >> 16:
                s = (s & 0xFFFF) + (s >> 16)
            struct.pack_into(">H", hdr, 10, ~s & 0xFFFF)
            pieces.append(head + bytes(hdr) + part)
        ident += 1
        if len(pieces) > 2:
            pieces[-1], pieces[-2] = pieces[-2], pieces[-1]
        for p in pieces:
            out += struct.pack("<IIII", ts, tu, len(p), len(p)) + p
    open(path, "wb").write(bytes(out))


def main(argv):
    if argv[1] == "decode":
        decode(*argv[2:5])
    elif argv[1] == "reencode":
        args = argv[2:7]
        mtu = int(argv[argv.index("--mtu") + 1]) if "--mtu" in argv else None
        reencode(*args, mtu=mtu, sll="--sll" in argv)
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv)
