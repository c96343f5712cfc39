#!/usr/bin/env python3
"""An Eclipse Cyclone DDS participant that stands in for a ROS 2 node in interop tests.

Cyclone is the DDS that ROS 2 Jazzy ships by default besides Fast DDS, and it shares no code
with RustDDS, so a sample that crosses between the two proves wire compatibility: RTPS
discovery, type names, XCDR1 layout, fragmentation and reliability.

  sub --type pointcloud2|navsatfix --topic rt/NAME --count K --timeout S
  pub --type pointcloud2|navsatfix --topic rt/NAME --count K [--points N] [--interval S]
      [--wait S] [--linger S]

Each received or published sample is printed to stdout as one JSON line; logs go to stderr.

Unless CYCLONEDDS_URI is set, the participant is confined to the loopback interface with
multicast off and unicast discovery to 127.0.0.1, so no test traffic leaves the machine.
"""

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
from cyclonedds.core import InstanceState, Policy, Qos, ReadCondition, SampleState, ViewState, WaitSet
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types
from cyclonedds.idl._machinery import BytesMachine
from cyclonedds.idl.annotations import final
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

# Loopback only: other addresses are off limits for test traffic, and lo has no multicast.
# The larger socket buffers let multi-megabyte samples arrive without receive-buffer drops
# (they take effect up to net.core.rmem_max / wmem_max).
LOOPBACK_CONFIG = """<CycloneDDS><Domain Id="any">
  <General>
    <Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>
    <AllowMulticast>false</AllowMulticast>
  </General>
  <Discovery>
    <ParticipantIndex>auto</ParticipantIndex>
    <MaxAutoParticipantIndex>30</MaxAutoParticipantIndex>
    <Peers><Peer address="127.0.0.1"/></Peers>
  </Discovery>
  <Internal>
    <SocketReceiveBufferSize min="default" max="64MB"/>
    <SocketSendBufferSize min="default" max="64MB"/>
  </Internal>
</Domain></CycloneDDS>"""


# --------------------------------------------------------------------- ROS 2 Jazzy types
# Field order and widths must match the .msg definitions exactly: XCDR1 has no member ids,
# and the type names are how ROS 2 peers match topics (a wrong name matches silently nothing).


@final
@dataclass
class Time(IdlStruct, typename='builtin_interfaces::msg::dds_::Time_'):
    sec: types.int32
    nanosec: types.uint32


@final
@dataclass
class Header(IdlStruct, typename='std_msgs::msg::dds_::Header_'):
    stamp: Time
    frame_id: str


@final
@dataclass
class PointField(IdlStruct, typename='sensor_msgs::msg::dds_::PointField_'):
    name: str
    offset: types.uint32
    datatype: types.uint8
    count: types.uint32


@final
@dataclass
class PointCloud2(IdlStruct, typename='sensor_msgs::msg::dds_::PointCloud2_'):
    header: Header
    height: types.uint32
    width: types.uint32
    fields: types.sequence[PointField]
    is_bigendian: bool
    point_step: types.uint32
    row_step: types.uint32
    data: types.sequence[types.uint8]
    is_dense: bool


@final
@dataclass
class NavSatStatus(IdlStruct, typename='sensor_msgs::msg::dds_::NavSatStatus_'):
    status: types.int8
    service: types.uint16


@final
@dataclass
class NavSatFix(IdlStruct, typename='sensor_msgs::msg::dds_::NavSatFix_'):
    header: Header
    status: NavSatStatus
    latitude: types.float64
    longitude: types.float64
    altitude: types.float64
    position_covariance: types.array[types.float64, 9]
    position_covariance_type: types.uint8


FLOAT32 = 7  # sensor_msgs/msg/PointField.FLOAT32


def log(msg: str) -> None:
    print(f'cyclone_peer: {msg}', file=sys.stderr, flush=True)


def emit(obj: dict) -> None:
    print(json.dumps(obj), flush=True)


def enable_fast_bytes() -> bool:
    """Make PointCloud2.data (de)serialise as `bytes` instead of a list of Python ints.

    Cyclone's Python binding encodes `sequence<uint8>` element by element through struct
    (~140 ms to encode and ~50 ms to decode 3.2 MB, as list[int]); its `bytes` machine
    writes the same wire form (u32 length, raw octets) in a few ms. Declaring the field as
    `bytes` is not an option: the binding cannot build an XTypes type object for it.
    So the declared type stays `sequence<uint8>` and only the member's codec is swapped,
    after checking it produces identical bytes; on any surprise the default codec stays.
    """
    probe = PointCloud2(
        header=Header(stamp=Time(sec=1, nanosec=2), frame_id='abc'),
        height=1, width=1, fields=[PointField(name='x', offset=0, datatype=FLOAT32, count=1)],
        is_bigendian=False, point_step=4, row_step=4, data=list(range(7)), is_dense=True,
    )
    try:
        idl = PointCloud2.__idl__
        idl.populate()
        expected = [probe.serialize(use_version_2=v) for v in (False, True)]
        saved = [m.members_machines['data'] for m in (idl.v1_machine, idl.v2_machine)]
        for m in (idl.v1_machine, idl.v2_machine):
            m.members_machines['data'] = BytesMachine()
        probe.data = bytes(probe.data)
        got = [probe.serialize(use_version_2=v) for v in (False, True)]
        if got == expected and PointCloud2.deserialize(got[0]).data == probe.data:
            return True
        for m, s in zip((idl.v1_machine, idl.v2_machine), saved):
            m.members_machines['data'] = s
        log('fast bytes codec gave different bytes; using the default codec')
    except (AttributeError, KeyError, TypeError) as exc:
        log(f'fast bytes codec unavailable ({exc!r}); using the default codec')
    return False


FAST_BYTES = False


# --------------------------------------------------------------------- samples and JSON


def pointcloud2_sample(i: int, points: int) -> PointCloud2:
    data = ((np.arange(points * 16, dtype=np.int64) * 31 + i) % 251).astype(np.uint8).tobytes()
    return PointCloud2(
        header=Header(stamp=Time(sec=1000 + i, nanosec=i * 7), frame_id='map'),
        height=1,
        width=points,
        fields=[PointField(name=n, offset=4 * k, datatype=FLOAT32, count=1)
                for k, n in enumerate(('x', 'y', 'z', 'intensity'))],
        is_bigendian=False,
        point_step=16,
        row_step=16 * points,
        data=data if FAST_BYTES else list(data),
        is_dense=True,
    )


def navsatfix_sample(i: int) -> NavSatFix:
    return NavSatFix(
        header=Header(stamp=Time(sec=1000 + i, nanosec=i * 7), frame_id='gnss'),
        status=NavSatStatus(status=0, service=1),
        latitude=31.28 + i * 1e-6,
        longitude=121.21 - i * 1e-6,
        altitude=4.5 + i,
        position_covariance=[k * 0.001 for k in range(9)],
        position_covariance_type=2,
    )


def pointcloud2_json(msg: PointCloud2) -> dict:
    data = msg.data if isinstance(msg.data, bytes) else bytes(msg.data)
    return {
        'stamp_sec': msg.header.stamp.sec,
        'stamp_nanosec': msg.header.stamp.nanosec,
        'frame_id': msg.header.frame_id,
        'height': msg.height,
        'width': msg.width,
        'fields': [{'name': f.name, 'offset': f.offset, 'datatype': f.datatype, 'count': f.count}
                   for f in msg.fields],
        'is_bigendian': msg.is_bigendian,
        'point_step': msg.point_step,
        'row_step': msg.row_step,
        'is_dense': msg.is_dense,
        'data_len': len(data),
        'data_sha256': hashlib.sha256(data).hexdigest(),
    }


def navsatfix_json(msg: NavSatFix) -> dict:
    return {
        'stamp_sec': msg.header.stamp.sec,
        'stamp_nanosec': msg.header.stamp.nanosec,
        'frame_id': msg.header.frame_id,
        'status': msg.status.status,
        'service': msg.status.service,
        'latitude': msg.latitude,
        'longitude': msg.longitude,
        'altitude': msg.altitude,
        'position_covariance': list(msg.position_covariance),
        'position_covariance_type': msg.position_covariance_type,
    }


KINDS = {
    'pointcloud2': (PointCloud2, pointcloud2_json),
    'navsatfix': (NavSatFix, navsatfix_json),
}


# --------------------------------------------------------------------- DDS plumbing


def qos(depth: int) -> Qos:
    return Qos(
        Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1)),
        Policy.History.KeepLast(depth),
        Policy.DataRepresentation(use_cdrv0_representation=True),
    )


def participant(domain_id: int) -> tuple[Domain | None, DomainParticipant]:
    if os.environ.get('CYCLONEDDS_URI'):
        return None, DomainParticipant(domain_id)
    # The Domain object must outlive the participant, or the config is dropped.
    domain = Domain(domain_id, LOOPBACK_CONFIG)
    return domain, DomainParticipant(domain_id)


def cmd_sub(args: argparse.Namespace) -> int:
    cls, to_json = KINDS[args.type]
    _domain, dp = participant(args.domain)
    topic = Topic(dp, args.topic, cls)
    reader = DataReader(dp, topic, qos=qos(args.depth))
    cond = ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any)
    waitset = WaitSet(dp)
    waitset.attach(cond)

    deadline = time.monotonic() + args.timeout
    received = 0
    log(f'subscribed to {args.topic} ({cls.__idl_typename__}), waiting for {args.count}')
    # Tell the publisher once this reader knows its writer: a volatile reliable reader
    # ignores whatever was written before it matched the writer.
    while reader.get_subscription_matched_status().current_count < 1:
        if time.monotonic() >= deadline:
            emit({'error': 'no writer matched', 'timeout_s': args.timeout})
            return 2
        time.sleep(0.02)
    emit({'event': 'writer_matched'})
    log('writer matched')
    while received < args.count:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            emit({'error': 'timeout', 'received': received, 'expected': args.count,
                  'timeout_s': args.timeout})
            return 2
        waitset.wait(duration(seconds=min(remaining, 1.0)))
        for sample in reader.take(N=args.count - received, condition=cond):
            if not isinstance(sample, cls):
                continue  # an instance-state change, not data
            latency_ms = (time.time_ns() - sample.sample_info.source_timestamp) / 1e6
            emit(to_json(sample))
            received += 1
            log(f'sample {received}/{args.count}: {latency_ms:.1f} ms after write')
    return 0


def cmd_pub(args: argparse.Namespace) -> int:
    cls, to_json = KINDS[args.type]
    _domain, dp = participant(args.domain)
    topic = Topic(dp, args.topic, cls)
    writer = DataWriter(dp, topic, qos=qos(args.depth))

    # Non-ROS peers cannot be counted from the Rust side, but the writer can count readers.
    deadline = time.monotonic() + args.wait
    while writer.get_publication_matched_status().current_count < 1:
        if time.monotonic() >= deadline:
            log(f'no reader matched within {args.wait} s; publishing anyway')
            break
        time.sleep(0.05)
    else:
        # The reader may not have matched this writer yet; give SEDP a moment both ways.
        time.sleep(min(0.3, max(0.0, deadline - time.monotonic())))
        log('reader matched')

    for i in range(args.count):
        sample = pointcloud2_sample(i, args.points) if args.type == 'pointcloud2' \
            else navsatfix_sample(i)
        t0 = time.perf_counter()
        writer.write(sample)
        log(f'sample {i + 1}/{args.count} written in {(time.perf_counter() - t0) * 1e3:.1f} ms')
        emit(to_json(sample))
        if args.interval > 0 and i + 1 < args.count:
            time.sleep(args.interval)

    t0 = time.perf_counter()
    acked = writer.wait_for_acks(duration(seconds=args.linger))
    log(f'{"all acked" if acked else "not all acked"} after {time.perf_counter() - t0:.2f} s')
    # Stay up a little longer so retransmissions and the reader's final ACKNACKs complete.
    time.sleep(max(0.0, min(args.linger, 0.5)))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument('--type', choices=sorted(KINDS), required=True)
    common.add_argument('--topic', required=True, help='DDS topic name, e.g. rt/lidar/points')
    common.add_argument('--count', type=int, required=True)
    common.add_argument('--domain', type=int, default=int(os.environ.get('ROS_DOMAIN_ID', '0')))
    common.add_argument('--depth', type=int, default=16, help='KeepLast history depth')
    common.add_argument('--no-fast-bytes', action='store_true',
                        help="keep Cyclone's element-wise codec for uint8 sequences")
    sub = parser.add_subparsers(dest='cmd', required=True)

    p = sub.add_parser('sub', parents=[common], help='receive and print K samples')
    p.add_argument('--timeout', type=float, required=True, help='seconds for all K samples')

    p = sub.add_parser('pub', parents=[common], help='publish K deterministic samples')
    p.add_argument('--points', type=int, default=1000, help='PointCloud2 width')
    p.add_argument('--interval', type=float, default=0.1, help='seconds between samples')
    p.add_argument('--wait', type=float, default=5.0, help='seconds to wait for a reader')
    p.add_argument('--linger', type=float, default=2.0,
                   help='at most this many seconds for reliable delivery after the last '
                        'write; ends 0.5 s after every matched reader has acknowledged')

    args = parser.parse_args()
    global FAST_BYTES
    FAST_BYTES = not args.no_fast_bytes and enable_fast_bytes()
    return cmd_sub(args) if args.cmd == 'sub' else cmd_pub(args)


if __name__ == '__main__':
    sys.exit(main())
