#!/usr/bin/env python3
"""Independent checks of `tjy bag convert` (ROS 1 bag -> ROS 2 MCAP bag) with rosbags.

Subcommands:
  write SRC.bag --seed S --per-type N [--compression none|bz2|lz4]
      a ROS 1 bag written by rosbags' rosbag1 writer: N random messages (the first of
      each type empty) of every type in rosbags' ROS 1 Noetic typestore, serialised by
      rosbags' own ROS 1 serialiser, one topic per type, and a latched /map_metadata
  compare SRC.bag OURS THEIRS --migrated T1,T2,...
      OURS is tjy's conversion of SRC.bag, THEIRS rosbags-convert's (--dst-typestore
      ros2_jazzy); prints JSON: per topic, whether the CDR bytes are identical; every
      message of OURS decoded by mcap-ros2-support's decoder from OURS's own schema text
      and compared, field by field, with rosbags' decoding of the ROS 1 message
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import random
import sys
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag1 import Reader, Writer
from rosbags.typesys import Stores, get_typestore

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cdr_fidelity import Generator, types_from_concatenated_msg  # noqa: E402


def cmd_write(args: argparse.Namespace) -> int:
    ts = get_typestore(Stores.ROS1_NOETIC)
    gen = Generator(ts, random.Random(args.seed))
    w = Writer(args.bag)
    if args.compression == 'bz2':
        w.set_compression(Writer.CompressionFormat.BZ2)
    elif args.compression == 'lz4':
        w.set_compression(Writer.CompressionFormat.LZ4)
    w.chunk_threshold = 64 * 1024
    w.open()
    t = 1_600_000_000_000_000_000
    count = 0
    for name in sorted(ts.types):
        conn = w.add_connection('/t/' + name.replace('/msg/', '/'), name, typestore=ts)
        for k in range(args.per_type):
            w.write(conn, t, ts.serialize_ros1(gen.message(name, empty=(k == 0)), name))
            t += 1_000_000
            count += 1
    latched = 'nav_msgs/msg/MapMetaData'
    conn = w.add_connection('/map_metadata', latched, typestore=ts, latching=1)
    w.write(conn, t, ts.serialize_ros1(gen.message(latched, empty=False), latched))
    w.close()
    print(json.dumps({'messages': count + 1}))
    return 0


def mcap_messages(folder: str, decode: bool) -> dict[str, list[tuple[int, bytes, Any]]]:
    out: dict[str, list[tuple[int, bytes, Any]]] = {}
    for f in sorted(glob.glob(folder + '/*.mcap')):
        with open(f, 'rb') as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            if decode:
                for _s, ch, m, d in reader.iter_decoded_messages():
                    out.setdefault(ch.topic, []).append((m.log_time, bytes(m.data), d))
            else:
                for _s, ch, m in reader.iter_messages():
                    out.setdefault(ch.topic, []).append((m.log_time, bytes(m.data), None))
    return out


def same(a: Any, b: Any, path: str, errors: list[str]) -> None:
    """`a`: rosbags' ROS 1 value; `b`: mcap-ros2's decoding of ours."""
    if hasattr(a, '__msgtype__'):
        # The type's fields, not its constants (rosbags keeps both on the class).
        for name, _desc in TS.fielddefs[a.__msgtype__][1]:
            if name == 'seq' and a.__msgtype__ == 'std_msgs/msg/Header':
                continue
            if name == 'structure_needs_at_least_one_member':  # rosbags' filler of empty types
                continue
            same(getattr(a, name), getattr(b, name.lower(), None), f'{path}.{name}', errors)
        return
    if isinstance(a, np.ndarray):
        a = a.tolist()
    if isinstance(b, (bytes, bytearray)):
        b = list(b)
    if isinstance(b, np.ndarray):
        b = b.tolist()
    if isinstance(a, list):
        if not isinstance(b, list) or len(a) != len(b):
            errors.append(f'{path}: {len(a)} elements, got {b!r:.80}')
            return
        for k, (x, y) in enumerate(zip(a, b)):
            same(x, y, f'{path}[{k}]', errors)
        return
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return
    if a != b:
        errors.append(f'{path}: {a!r:.80} != {b!r:.80}')


TS = get_typestore(Stores.ROS1_NOETIC)


def cmd_compare(args: argparse.Namespace) -> int:
    ts = TS
    migrated = {t for t in args.migrated.split(',') if t}
    ours = mcap_messages(args.ours, decode=True)
    theirs = mcap_messages(args.theirs, decode=False)
    result: dict[str, Any] = {'topics': 0, 'identical': 0, 'migrated': [], 'differing': [],
                              'decoded': 0, 'value_errors': [], 'missing': []}
    with Reader(args.bag) as r:
        source: dict[str, list[tuple[int, Any]]] = {}
        types = {}
        for c in r.connections:
            # Types the store lacks (a driver's own) from the definition the bag carries.
            if c.msgtype not in ts.fielddefs:
                ts.register(types_from_concatenated_msg(c.msgtype, c.msgdef.data))
        for c, t, raw in r.messages():
            source.setdefault(c.topic, []).append((t, ts.deserialize_ros1(raw, c.msgtype)))
            types[c.topic] = c.msgtype
    for topic, msgs in sorted(source.items()):
        result['topics'] += 1
        mine = ours.get(topic)
        if mine is None or len(mine) != len(msgs):
            result['missing'].append(topic)
            continue
        if [(t, d) for t, d, _ in mine] == [(t, d) for t, d, _ in theirs.get(topic, [])]:
            result['identical'] += 1
        elif types[topic] in migrated:
            result['migrated'].append(topic)
        else:
            result['differing'].append(topic)
        for (t, value), (t2, _, decoded) in zip(msgs, mine):
            result['decoded'] += 1
            errors: list[str] = []
            if t != t2:
                errors.append(f'log time {t2} != {t}')
            same(value, decoded, topic, errors)
            result['value_errors'].extend(errors[:3])
    print(json.dumps(result))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='cmd', required=True)
    p = sub.add_parser('write')
    p.add_argument('bag', type=Path)
    p.add_argument('--seed', type=int, required=True)
    p.add_argument('--per-type', type=int, required=True)
    p.add_argument('--compression', choices=['none', 'bz2', 'lz4'], default='none')
    p = sub.add_parser('compare')
    p.add_argument('bag', type=Path)
    p.add_argument('ours')
    p.add_argument('theirs')
    p.add_argument('--migrated', default='')
    args = parser.parse_args()
    return {'write': cmd_write, 'compare': cmd_compare}[args.cmd](args)


if __name__ == '__main__':
    sys.exit(main())
