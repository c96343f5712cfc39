//! `tjy bag convert` (ROS 1 bag → ROS 2 MCAP bag) against rosbags, an independent
//! implementation of both formats (`scripts/peers/ros1_convert.py`):
//! - a bag written by rosbags' rosbag1 writer holding random messages of all 164 types of
//!   its ROS 1 Noetic typestore converts to the very CDR bytes `rosbags-convert
//!   --dst-typestore ros2_jazzy` writes, for every type rosbags does not migrate (those
//!   whose ROS 2 definition gained or lost fields; of those, the ones tjy defines, `Marker`
//!   and `MarkerArray`, are migrated to its definitions with the same bytes, the others
//!   keep their ROS 1 layout);
//! - every converted message, of every type, decodes by the schema text we wrote through
//!   mcap-ros2-support's decoder to the values rosbags reads from the ROS 1 message;
//! - the real ouster-ros bag converts to what rosbags-convert gives;
//! - a truncated bag, a malformed message and a topic filter that matches nothing are
//!   named errors that leave no output behind; `--skip-malformed` counts and goes on.

use std::path::{Path, PathBuf};
use std::process::Command;

fn tjy() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tjy"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_cli_convert_{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("tmp dir");
    let p = d.join(name);
    let _ = std::fs::remove_dir_all(&p);
    let _ = std::fs::remove_file(&p);
    p
}

fn python() -> PathBuf {
    tjy_graph::testing::peer_python()
}

fn peer_script() -> PathBuf {
    tjy_graph::testing::workspace_root().join("scripts/peers/ros1_convert.py")
}

fn peer(args: &[&std::ffi::OsStr]) -> serde_json::Value {
    let out = Command::new(python()).arg(peer_script()).args(args).output().expect("peer");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("peer json")
}

/// rosbags-convert's conversion of `src` into `dst`; returns the types it migrated.
fn rosbags_convert(src: &Path, dst: &Path) -> Vec<String> {
    let exe = python().with_file_name("rosbags-convert");
    let out = Command::new(exe)
        .args(["--src".as_ref(), src.as_os_str(), "--dst".as_ref(), dst.as_os_str()])
        .args(["--dst-storage", "mcap", "--dst-typestore", "ros2_jazzy"])
        .output()
        .expect("rosbags-convert");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let said = [out.stdout, out.stderr].concat();
    String::from_utf8_lossy(&said)
        .lines()
        .filter_map(|l| l.split_once("will be migrated: ").map(|(_, t)| t.trim().to_string()))
        .collect()
}

fn convert(src: &Path, dst: &Path, extra: &[&str]) -> std::process::Output {
    tjy().args(["bag", "convert"]).arg(src).arg(dst).args(extra).output().expect("tjy bag convert")
}

fn compare(src: &Path, ours: &Path, theirs: &Path, migrated: &[String]) -> serde_json::Value {
    let m = migrated.join(",");
    peer(&[
        "compare".as_ref(),
        src.as_os_str(),
        ours.as_os_str(),
        theirs.as_os_str(),
        "--migrated".as_ref(),
        m.as_ref(),
    ])
}

#[test]
fn every_noetic_type_converts_as_rosbags_converts_it() {
    for (compression, seed) in [("bz2", "5"), ("lz4", "6"), ("none", "7")] {
        let src = tmp(&format!("all_{compression}.bag"));
        let wrote = peer(&[
            "write".as_ref(),
            src.as_os_str(),
            "--seed".as_ref(),
            seed.as_ref(),
            "--per-type".as_ref(),
            "3".as_ref(),
            "--compression".as_ref(),
            compression.as_ref(),
        ]);
        let (ours, theirs) = (tmp(&format!("ours_{compression}")), tmp(&format!("theirs_{compression}")));
        let out = convert(&src, &ours, &["--json"]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let summary: serde_json::Value = serde_json::from_slice(&out.stdout).expect("summary");
        assert_eq!(summary["messages"], wrote["messages"], "{compression}");
        assert_eq!(summary["skipped"], 0);
        assert_eq!(summary["topics"]["/map_metadata"]["latched"], true);
        assert_eq!(summary["topics"]["/t/sensor_msgs/Imu"]["msgtype"], "sensor_msgs/msg/Imu");
        let migrated = rosbags_convert(&src, &theirs);
        let c = compare(&src, &ours, &theirs, &migrated);
        let topics = c["topics"].as_u64().expect("topics");
        assert!(topics >= 160, "{c}");
        assert_eq!(c["differing"], serde_json::json!([]), "{compression}: bytes differ from rosbags': {c}");
        assert_eq!(c["missing"], serde_json::json!([]), "{c}");
        assert_eq!(c["value_errors"], serde_json::json!([]), "{compression}: {c}");
        assert_eq!(c["decoded"], wrote["messages"], "{c}");
        let n_migrated = c["migrated"].as_array().map_or(0, Vec::len) as u64;
        assert_eq!(c["identical"].as_u64().expect("identical") + n_migrated, topics, "{c}");
        assert!(n_migrated <= 10, "{c}");
        // Types tjy defines are migrated to its definitions as rosbags migrates them (the
        // bytes are the same: Marker, MarkerArray); only the others keep their ROS 1 layout.
        for t in c["migrated"].as_array().into_iter().flatten() {
            let name = t.as_str().and_then(|t| t.strip_prefix("/t/")).expect("topic").replacen('/', "/msg/", 1);
            assert!(tjy_msgs::registry::by_name(&name).is_none(), "{name} is tjy's and differs from rosbags': {c}");
        }
        assert!(c["identical"].as_u64() >= Some(topics - 6), "{c}");
        // Our own reader takes the converted bag whole.
        let info = tjy().args(["bag", "info"]).arg(&ours).arg("--json").output().expect("info");
        assert!(info.status.success(), "{}", String::from_utf8_lossy(&info.stderr));
        let info: serde_json::Value = serde_json::from_slice(&info.stdout).expect("info json");
        assert_eq!(info["message_count"], wrote["messages"]);
    }
}

#[test]
fn the_real_ouster_bag_converts_as_rosbags_converts_it() {
    let src = tjy_graph::testing::data_dir().join("bags/ouster/512x10_raw.bag");
    let (ours, theirs) = (tmp("ouster_ours"), tmp("ouster_theirs"));
    let out = convert(&src, &ours, &["--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let migrated = rosbags_convert(&src, &theirs);
    let c = compare(&src, &ours, &theirs, &migrated);
    assert_eq!((c["topics"].as_u64(), c["identical"].as_u64()), (Some(3), Some(3)), "{c}");
    assert_eq!(c["value_errors"], serde_json::json!([]), "{c}");
    assert_eq!(c["decoded"], 43, "{c}");
    // --topic keeps only the packets asked for.
    let only = tmp("ouster_lidar");
    let out = convert(&src, &only, &["--topic", "/os_node0/lidar_packets", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).expect("summary");
    assert_eq!((s["messages"].as_u64(), s["topics"].as_object().map(|t| t.len())), (Some(32), Some(1)), "{s}");
}

#[test]
fn bad_input_is_named_and_leaves_nothing_behind() {
    let src = tjy_graph::testing::data_dir().join("bags/ouster/512x10_raw.bag");
    let bytes = std::fs::read(&src).expect("bag");
    // Truncated inside its first chunk.
    let cut = tmp("cut.bag");
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).expect("write");
    let dst = tmp("cut_out");
    let out = convert(&cut, &dst, &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("cut.bag") && err.contains("truncated"), "{err}");
    assert!(!dst.exists(), "the partial output is removed");
    // A topic filter that matches nothing names what the bag has.
    let out = convert(&src, &dst, &["--topic", "/nope"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("/nope") && err.contains("/os_node0/metadata"), "{err}");
    assert!(!dst.exists());
    // A message that does not match its definition: a string that claims more bytes
    // than it has, written by rosbags as raw bytes among good ones.
    let bad = tmp("bad.bag");
    let script = "import sys\nfrom rosbags.rosbag1 import Writer\nfrom rosbags.typesys import Stores, get_typestore\n\
        ts = get_typestore(Stores.ROS1_NOETIC)\nw = Writer(sys.argv[1]); w.open()\n\
        c = w.add_connection('/chatter', 'std_msgs/msg/String', typestore=ts)\n\
        S = ts.types['std_msgs/msg/String']\n\
        w.write(c, 1, ts.serialize_ros1(S(data='ok'), 'std_msgs/msg/String'))\n\
        w.write(c, 2, b'\\x09\\x00\\x00\\x00ab')\n\
        w.write(c, 3, ts.serialize_ros1(S(data='fine'), 'std_msgs/msg/String'))\nw.close()\n";
    let st = Command::new(python()).arg("-c").arg(script).arg(&bad).status().expect("python");
    assert!(st.success());
    let out = convert(&bad, &dst, &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("/chatter") && err.contains("recorded at 2 ns"), "{err}");
    assert!(err.contains("String.data"), "the field is named: {err}");
    assert!(!dst.exists());
    let out = convert(&bad, &dst, &["--skip-malformed", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).expect("summary");
    assert_eq!((s["messages"].as_u64(), s["skipped"].as_u64()), (Some(2), Some(1)), "{s}");
    assert!(s["topics"]["/chatter"]["first_error"].as_str().is_some_and(|e| e.contains("String.data")), "{s}");
    // The output must not exist already.
    let out = convert(&bad, &dst, &[]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("exist"));
}

/// A ROS 1 bag written by rosbags: 3 PointCloud2 messages of known points on /points, the
/// same on /points2, and an IMU topic.
fn cloud_bag(path: &Path) {
    let script = "import sys\nimport numpy as np\nfrom rosbags.rosbag1 import Writer\n\
        from rosbags.typesys import Stores, get_typestore\nts = get_typestore(Stores.ROS1_NOETIC)\nT = ts.types\n\
        w = Writer(sys.argv[1]); w.open()\n\
        a = w.add_connection('/points', 'sensor_msgs/msg/PointCloud2', typestore=ts)\n\
        b = w.add_connection('/points2', 'sensor_msgs/msg/PointCloud2', typestore=ts)\n\
        i = w.add_connection('/imu', 'sensor_msgs/msg/Imu', typestore=ts)\n\
        F = [T['sensor_msgs/msg/PointField'](name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate(['x', 'y', 'z', 'intensity'])]\n\
        for k in range(3):\n\
        \x20   pts = np.array([[k, j, 0.5 * j, 10 * k + j] for j in range(100)], dtype=np.float32)\n\
        \x20   st = T['builtin_interfaces/msg/Time'](sec=100 + k, nanosec=0)\n\
        \x20   h = T['std_msgs/msg/Header'](seq=k, stamp=st, frame_id='velodyne')\n\
        \x20   m = T['sensor_msgs/msg/PointCloud2'](header=h, height=1, width=100, fields=F, is_bigendian=False, point_step=16, row_step=1600, data=pts.view(np.uint8).reshape(-1), is_dense=True)\n\
        \x20   raw = ts.serialize_ros1(m, 'sensor_msgs/msg/PointCloud2')\n\
        \x20   w.write(a, (100 + k) * 10**9, raw); w.write(b, (100 + k) * 10**9, raw)\n\
        w.close()\n";
    let st = Command::new(python()).arg("-c").arg(script).arg(path).status().expect("python");
    assert!(st.success());
}

fn ingest(args: &[&std::ffi::OsStr]) -> std::process::Output {
    tjy().arg("ingest").args(args).output().expect("tjy ingest")
}

#[test]
fn the_clouds_of_a_bag_ingest_from_ros1_and_from_its_conversion_alike() {
    let src = tmp("clouds.bag");
    cloud_bag(&src);
    // Two PointCloud2 topics: which one must be said.
    let out = ingest(&[src.as_os_str(), "--out".as_ref(), tmp("x.ply").as_os_str()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("/points, /points2") && err.contains("--bag-topic"), "{err}");
    let all = tmp("all.ply");
    let out = ingest(&[
        src.as_os_str(),
        "--bag-topic".as_ref(),
        "/points".as_ref(),
        "--out".as_ref(),
        all.as_os_str(),
        "--json".as_ref(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!((s["points"].as_u64(), s["inputs"][0]["bag"]["clouds"].as_u64()), (Some(300), Some(3)), "{s}");
    let c = tjy_cloud::read(&all).expect("ply");
    assert_eq!(c.xyz[150], [1.0, 50.0, 25.0]);
    assert_eq!(c.intensity.as_ref().map(|i| i[150]), Some(60.0));
    // One file per message, from the converted ROS 2 bag: the same points.
    let ros2 = tmp("clouds_ros2");
    assert!(convert(&src, &ros2, &["--topic", "/points"]).status.success());
    let dir = tmp("frames");
    std::fs::create_dir_all(&dir).expect("dir");
    let pattern = dir.join("{}.pcd");
    let out = ingest(&[ros2.as_os_str(), "--out".as_ref(), pattern.as_os_str(), "--json".as_ref()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for k in 0..3 {
        let f = tjy_cloud::read(dir.join(format!("{k:06}.pcd"))).expect("frame file");
        assert_eq!(f.xyz, c.xyz[100 * k..100 * (k + 1)].to_vec(), "frame {k}");
    }
    assert!(!dir.join("000003.pcd").exists());
}
