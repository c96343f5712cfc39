#!/usr/bin/env python3
"""Independent check of our CDR encoder against rosbags' ROS 2 Jazzy typestore.

rosbags has its own code generator for CDR (de)serialisers, written without reference to
ours, so agreement byte for byte is evidence that both follow the XCDR1 layout that ROS 2
peers put on the wire (alignment, string NULs, sequence lengths).

Subcommands:
  check FILE.jsonl      decode each record with rosbags, re-encode, require identical bytes
  generate ...          write random messages (as rosbags encodes them) for the Rust side
  fields TYPE           print a type's field list, to check definitions field for field

Every subcommand takes --msg-defs FILE.json to register extra types from .msg text
(the concatenated form MCAP stores as a ros2msg schema).
"""

from __future__ import annotations

import argparse
import json
import math
import random
import struct
import sys
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import TypesysError, normalize_fieldname
from rosbags.typesys.msg import denormalize_msgtype, normalize_msgtype

SECTION_SEPARATOR = '=' * 80

INT_RANGES = {
    'int8': (-(2**7), 2**7 - 1),
    'int16': (-(2**15), 2**15 - 1),
    'int32': (-(2**31), 2**31 - 1),
    'int64': (-(2**63), 2**63 - 1),
    'uint8': (0, 2**8 - 1),
    'uint16': (0, 2**16 - 1),
    'uint32': (0, 2**32 - 1),
    'uint64': (0, 2**64 - 1),
    # rosbags packs `byte` as a signed octet ('b') and `char` as unsigned ('B').
    'byte': (-(2**7), 2**7 - 1),
    'char': (0, 2**8 - 1),
}

# numpy dtypes rosbags expects for arrays/sequences of base types.
NP_DTYPES = {'bool': np.bool_, 'byte': np.int8, 'char': np.uint8} | {
    t: np.dtype(t).type
    for t in ('int8', 'int16', 'int32', 'int64', 'uint8', 'uint16', 'uint32', 'uint64',
              'float32', 'float64')
}

STRING_MAX_LEN = 17
SEQUENCE_MAX_LEN = 5
BYTE_SEQUENCE_MAX_LEN = 40
ASCII_LETTERS = 'abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ'


def load_typestore(msg_defs: Path | None) -> Any:
    ts = get_typestore(Stores.ROS2_JAZZY)
    if msg_defs is not None:
        for name, text in json.loads(msg_defs.read_text()).items():
            ts.register(types_from_concatenated_msg(name, text))
    return ts


def types_from_concatenated_msg(name: str, text: str) -> dict:
    """Parse a main .msg section plus its `MSG: pkg/Type` dependency sections.

    Each section is parsed with its own type name so that relative references inside it
    (`Foo` meaning `<same pkg>/msg/Foo`) resolve the way ROS does.
    """
    sections: list[list[str]] = [[]]
    for line in text.splitlines():
        if line.strip() == SECTION_SEPARATOR:
            sections.append([])
        else:
            sections[-1].append(line)

    typs: dict = {}
    typs.update(get_types_from_msg('\n'.join(sections[0]), normalize_msgtype(name)))
    for lines in sections[1:]:
        while lines and not lines[0].strip():
            lines.pop(0)
        if not lines:
            continue
        header = lines[0].strip()
        if not header.startswith('MSG:'):
            raise ValueError(f'dependency section of {name!r} lacks a "MSG: pkg/Type" line')
        dep = normalize_msgtype(header.removeprefix('MSG:').strip())
        typs.update(get_types_from_msg('\n'.join(lines[1:]), dep))
    return typs


# ----------------------------------------------------------------------------- fields


def desc_to_ros_type(desc: tuple) -> str:
    """Render a rosbags field descriptor the way a .msg file spells the type."""
    kind, arg = desc
    if kind == Nodetype.BASE:
        base, bound = arg
        return f'{base}<={bound}' if base == 'string' and bound else base
    if kind == Nodetype.NAME:
        return denormalize_msgtype(arg)
    inner, count = arg
    inner_str = desc_to_ros_type(inner)
    if kind == Nodetype.ARRAY:
        return f'{inner_str}[{count}]'
    return f'{inner_str}[<={count}]' if count else f'{inner_str}[]'


def cmd_fields(ts: Any, args: argparse.Namespace) -> int:
    constants, fields = ts.fielddefs[args.type]
    field_list = [{'name': n, 'type': desc_to_ros_type(d)} for n, d in fields]
    if args.constants:
        out: Any = {
            'fields': field_list,
            'constants': [{'name': n, 'type': t, 'value': v} for n, t, v in constants],
        }
    else:
        out = field_list
    print(json.dumps(out))
    return 0


# ----------------------------------------------------------------------------- generate


class Generator:
    def __init__(self, ts: Any, rng: random.Random) -> None:
        self.ts = ts
        self.rng = rng

    def integer(self, base: str) -> int:
        lo, hi = INT_RANGES[base]
        roll = self.rng.random()
        if roll < 0.3:
            return self.rng.choice([lo, hi, 0, 1, hi - 1, lo + 1, -1 if lo < 0 else 2])
        return self.rng.randint(lo, hi)

    def floating(self, base: str) -> float:
        single = base == 'float32'
        roll = self.rng.random()
        if roll < 0.25:
            finfo = np.finfo(np.float32 if single else np.float64)
            value = self.rng.choice([
                0.0, 1.0, -1.0, float(finfo.max), float(-finfo.max), float(finfo.tiny),
                float(-finfo.tiny), float(finfo.smallest_subnormal), float(finfo.eps),
            ])
        elif roll < 0.5:
            value = self.rng.uniform(-1e6, 1e6)
        else:
            # Uniform over bit patterns reaches every exponent, subnormals included.
            while True:
                if single:
                    value = struct.unpack('<f', self.rng.getrandbits(32).to_bytes(4, 'little'))[0]
                else:
                    value = struct.unpack('<d', self.rng.getrandbits(64).to_bytes(8, 'little'))[0]
                if math.isfinite(value):
                    break
        if single:
            value = struct.unpack('<f', struct.pack('<f', value))[0]
        return value

    def string(self, bound: int, empty: bool) -> str:
        if empty:
            return ''
        hi = min(STRING_MAX_LEN, bound) if bound else STRING_MAX_LEN
        return ''.join(self.rng.choice(ASCII_LETTERS) for _ in range(self.rng.randint(0, hi)))

    def scalar(self, base: str, bound: int, empty: bool) -> Any:
        if base == 'string':
            return self.string(bound, empty)
        if base == 'bool':
            return self.rng.random() < 0.5
        if base in ('float32', 'float64'):
            return self.floating(base)
        if base in INT_RANGES:
            return self.integer(base)
        raise ValueError(f'base type {base!r} is not supported by rosbags CDR')

    def value(self, desc: tuple, empty: bool) -> Any:
        kind, arg = desc
        if kind == Nodetype.BASE:
            return self.scalar(arg[0], arg[1], empty)
        if kind == Nodetype.NAME:
            return self.message(arg, empty)

        inner, count = arg
        if kind == Nodetype.ARRAY:
            length = count
        elif empty:
            length = 0
        else:
            is_bytes = inner[0] == Nodetype.BASE and inner[1][0] in ('uint8', 'byte', 'char')
            hi = BYTE_SEQUENCE_MAX_LEN if is_bytes else SEQUENCE_MAX_LEN
            length = self.rng.randint(0, min(hi, count) if count else hi)

        items = [self.value(inner, empty) for _ in range(length)]
        if inner[0] == Nodetype.BASE and inner[1][0] != 'string':
            return np.array(items, dtype=NP_DTYPES[inner[1][0]])
        return items

    def message(self, typename: str, empty: bool) -> Any:
        _, fields = self.ts.fielddefs[typename]
        values = {normalize_fieldname(n): self.value(d, empty) for n, d in fields}
        return self.ts.types[typename](**values)


def cmd_generate(ts: Any, args: argparse.Namespace) -> int:
    rng = random.Random(args.seed)
    gen = Generator(ts, rng)
    types = [t.strip() for t in args.types.split(',') if t.strip()]
    with args.out.open('w') as out:
        for typename in types:
            for k in range(args.per_type):
                msg = gen.message(typename, empty=(k == 0))
                raw = bytes(ts.serialize_cdr(msg, typename, little_endian=True))
                out.write(json.dumps({'type': typename, 'cdr_hex': raw.hex()}) + '\n')
    return 0


# ----------------------------------------------------------------------------- check


def first_diff(a: bytes, b: bytes) -> int:
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y:
            return i
    return min(len(a), len(b))


def cmd_check(ts: Any, args: argparse.Namespace) -> int:
    checked = 0
    mismatches = []
    with args.file.open() as lines:
        for lineno, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            checked += 1
            typename = None
            try:
                record = json.loads(line)
                typename = record['type']
                raw = bytes.fromhex(record['cdr_hex'])
                msg = ts.deserialize_cdr(raw, typename)
                # Re-encode in the byte order the input declares, so a BE input is judged fairly.
                again = bytes(ts.serialize_cdr(msg, typename, little_endian=raw[1] == 1))
            except Exception as exc:  # noqa: BLE001 - every failure is a finding; keep going
                mismatches.append({'line': lineno, 'type': typename,
                                   'error': f'{type(exc).__name__}: {exc}',
                                   'first_diff_offset': None})
                continue
            if again != raw:
                offset = first_diff(raw, again)
                detail = f're-encoded {len(again)} bytes, input {len(raw)} bytes'
                if len(raw) > len(again) and raw[: len(again)] == again:
                    detail += ' (input has trailing bytes, e.g. padding to 4)'
                mismatches.append({'line': lineno, 'type': typename, 'error': detail,
                                   'first_diff_offset': offset})
    print(json.dumps({'checked': checked, 'mismatches': mismatches}))
    return 1 if mismatches else 0


# ----------------------------------------------------------------------------- main


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument('--msg-defs', type=Path,
                        help='JSON object {"pkg/msg/Type": "<concatenated .msg text>"}')
    sub = parser.add_subparsers(dest='cmd', required=True)

    p = sub.add_parser('check', parents=[common], help='round-trip CDR records through rosbags')
    p.add_argument('file', type=Path)

    p = sub.add_parser('generate', parents=[common], help='write random CDR records')
    p.add_argument('--seed', type=int, required=True)
    p.add_argument('--per-type', type=int, required=True)
    p.add_argument('--types', required=True, help='comma-separated pkg/msg/Type names')
    p.add_argument('--out', type=Path, required=True)

    p = sub.add_parser('fields', parents=[common], help="print a type's fields as JSON")
    p.add_argument('type')
    p.add_argument('--constants', action='store_true',
                   help='print {"fields": [...], "constants": [...]} instead of the list')

    args = parser.parse_args()
    try:
        # A conflicting definition of a known type (e.g. std_msgs/msg/Header) is a finding.
        ts = load_typestore(args.msg_defs)
    except (OSError, ValueError, TypesysError) as exc:
        print(f'cdr_fidelity: cannot load --msg-defs: {type(exc).__name__}: {exc}', file=sys.stderr)
        return 2
    for name in [getattr(args, 'type', None), *getattr(args, 'types', '').split(',')]:
        if name and name.strip() and name.strip() not in ts.fielddefs:
            print(f'cdr_fidelity: unknown type {name.strip()!r}', file=sys.stderr)
            return 2
    return {'check': cmd_check, 'generate': cmd_generate, 'fields': cmd_fields}[args.cmd](ts, args)


if __name__ == '__main__':
    sys.exit(main())
