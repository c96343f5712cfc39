//! The ROS 1 bag reader against an independent writer: Python `rosbags` (its
//! `rosbag1.Writer`) writes bags of real message types, serialised by its own ROS 1
//! serialiser, uncompressed, bz2 and lz4, in many small chunks; every connection and every
//! message (topic, type, md5sum, record time, bytes) must read back as written, whole and
//! streamed. Then `rosbags`' reader is given our reading to confirm it read the same file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use tjy_graph::bag::ros1::{Ros1Bag, Ros1Connection, Ros1Message};

const WRITE: &str = r#"
import json, sys
from pathlib import Path
import numpy as np
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_typestore

ts = get_typestore(Stores.ROS1_NOETIC)
String = ts.types['std_msgs/msg/String']
Header = ts.types['std_msgs/msg/Header']
Time = ts.types['builtin_interfaces/msg/Time']
Imu = ts.types['sensor_msgs/msg/Imu']
Quat = ts.types['geometry_msgs/msg/Quaternion']
Vec3 = ts.types['geometry_msgs/msg/Vector3']
Packet = ts.types['sensor_msgs/msg/PointCloud2']
Field = ts.types['sensor_msgs/msg/PointField']

out = Path(sys.argv[1])
manifest = {}
for comp in ['none', 'bz2', 'lz4']:
    path = out / f'{comp}.bag'
    w = Writer(path)
    if comp == 'bz2':
        w.set_compression(Writer.CompressionFormat.BZ2)
    if comp == 'lz4':
        w.set_compression(Writer.CompressionFormat.LZ4)
    w.chunk_threshold = 4096  # many chunks
    w.open()
    c_str = w.add_connection('/chatter', String.__msgtype__, typestore=ts)
    c_imu = w.add_connection('/imu', Imu.__msgtype__, typestore=ts)
    c_pc = w.add_connection('/points', Packet.__msgtype__, typestore=ts)
    msgs = []
    rng = np.random.default_rng(3)
    for i in range(300):
        t = 1_700_000_000_000_000_000 + i * 10_000_000
        stamp = Time(sec=t // 10**9, nanosec=t % 10**9)
        if i % 3 == 0:
            conn, m = c_str, String(data='hello ' * (i % 17) + str(i))
        elif i % 3 == 1:
            cov = np.arange(9, dtype=np.float64) * i
            conn, m = c_imu, Imu(header=Header(seq=i, stamp=stamp, frame_id='imu'),
                                 orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=cov,
                                 angular_velocity=Vec3(x=0.1 * i, y=0.0, z=-1.0), angular_velocity_covariance=cov,
                                 linear_acceleration=Vec3(x=0.0, y=9.8, z=0.0), linear_acceleration_covariance=cov)
        else:
            n = int(rng.integers(1, 400))
            data = rng.integers(0, 256, size=n * 12, dtype=np.uint8)
            fields = [Field(name=a, offset=4 * k, datatype=7, count=1) for k, a in enumerate('xyz')]
            conn, m = c_pc, Packet(header=Header(seq=i, stamp=stamp, frame_id='os_sensor'), height=1, width=n,
                                   fields=fields, is_bigendian=False, point_step=12, row_step=12 * n, data=data,
                                   is_dense=True)
        raw = ts.serialize_ros1(m, conn.msgtype)
        w.write(conn, t, raw)
        msgs.append({'topic': conn.topic, 'time_ns': t, 'hex': bytes(raw).hex()})
    w.close()
    conns = {c.topic: {'msgtype': c.msgtype, 'md5sum': c.digest} for c in [c_str, c_imu, c_pc]}
    manifest[comp] = {'connections': conns, 'messages': msgs}
print(json.dumps(manifest))
"#;

const READ: &str = r#"
import json, sys
from rosbags.rosbag1 import Reader
with Reader(sys.argv[1]) as r:
    print(json.dumps([[c.topic, t, bytes(raw).hex()] for c, t, raw in r.messages()]))
"#;

fn python(script: &str, args: &[&Path]) -> serde_json::Value {
    let out = std::process::Command::new(tjy_graph::testing::peer_python())
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .expect("python rosbags");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("json")
}

fn rows(bag: &BTreeMap<u32, Ros1Connection>, messages: &[Ros1Message]) -> Vec<(String, u64, String)> {
    let hex = |d: &[u8]| d.iter().map(|b| format!("{b:02x}")).collect::<String>();
    messages.iter().map(|m| (bag[&m.conn].topic.clone(), m.time_ns, hex(&m.data))).collect()
}

#[test]
fn bags_written_by_rosbags_read_back_exactly_in_every_compression() {
    let dir = std::env::temp_dir().join(format!("tjy_ros1_peer_{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let manifest = python(WRITE, &[&dir]);
    for comp in ["none", "bz2", "lz4"] {
        let path: PathBuf = dir.join(format!("{comp}.bag"));
        let want = &manifest[comp];
        let bag = Ros1Bag::read(&path).unwrap_or_else(|e| panic!("{comp}: {e}"));
        assert_eq!(bag.connections.len(), 3, "{comp}");
        for c in bag.connections.values() {
            let w = &want["connections"][&c.topic];
            // rosbags names types the ROS 2 way (`pkg/msg/Name`); the bag holds ROS 1's.
            assert_eq!(w["msgtype"].as_str().map(|t| t.replace("/msg/", "/")), Some(c.msgtype.clone()), "{comp}");
            assert_eq!(w["md5sum"].as_str(), Some(c.md5sum.as_str()), "{comp} {}", c.topic);
        }
        let theirs: Vec<(String, u64, String)> = want["messages"]
            .as_array()
            .expect("messages")
            .iter()
            .map(|m| {
                (
                    m["topic"].as_str().expect("topic").to_owned(),
                    m["time_ns"].as_u64().expect("t"),
                    m["hex"].as_str().expect("hex").to_owned(),
                )
            })
            .collect();
        assert_eq!(theirs.len(), 300);
        let ours = rows(&bag.connections, &bag.messages);
        assert_eq!(ours, theirs, "{comp}: read whole");
        let mut streamed = Vec::new();
        let conns = Ros1Bag::stream(&path, &mut |_, conn, time_ns, data| {
            streamed.push(Ros1Message { conn, time_ns, data: data.to_vec() });
            std::ops::ControlFlow::Continue(())
        })
        .unwrap_or_else(|e| panic!("{comp}: {e}"));
        assert_eq!(conns, bag.connections, "{comp}");
        assert_eq!(rows(&conns, &streamed), theirs, "{comp}: streamed");
        // And rosbags' own reader agrees with what we read from the same file.
        let read_back: Vec<(String, u64, String)> = serde_json::from_value(python(READ, &[&path])).expect("rows");
        assert_eq!(read_back, ours, "{comp}: rosbags' reader");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
