//! DDS interop with an independent implementation: an Eclipse Cyclone DDS participant
//! (Python `cyclonedds`, XCDR1, reliable + keep-last, topic `rt/...`, type
//! `sensor_msgs::msg::dds_::PointCloud2_`) receives our PointCloud2 and NavSatFix with
//! identical bytes, and we receive the ones it publishes.
//!
//! Needs the peer venv: run the README's test command (`scripts/test.sh`).

use sha2::{Digest, Sha256};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;
use tjy_graph::{Backend, DdsConfig, GraphContext, Qos};
use tjy_msgs::{CloudLayout, Header, NavSatFix, NavSatStatus, PointCloud2, Time};

fn root() -> PathBuf {
    tjy_graph::testing::workspace_root()
}

fn python() -> PathBuf {
    tjy_graph::testing::peer_python()
}

fn peer() -> Command {
    let mut c = Command::new(python());
    c.arg(root().join("scripts/peers/cyclone_peer.py"));
    c
}

/// The peer's deterministic cloud `i` (see cyclone_peer.py).
fn cloud(i: u32, n: usize) -> PointCloud2 {
    let mut c = CloudLayout::xyzi()
        .zeroed_cloud(Header { stamp: Time { sec: 1000 + i as i32, nanosec: i * 7 }, frame_id: "map".into() }, n);
    for (j, b) in c.data.iter_mut().enumerate() {
        *b = ((j as u64 * 31 + u64::from(i)) % 251) as u8;
    }
    c
}

fn fix(i: u32) -> NavSatFix {
    let mut cov = [0.0; 9];
    for (k, c) in cov.iter_mut().enumerate() {
        *c = k as f64 * 0.001;
    }
    NavSatFix {
        header: Header { stamp: Time { sec: 1000 + i as i32, nanosec: i * 7 }, frame_id: "gnss".into() },
        status: NavSatStatus { status: 0, service: 1 },
        latitude: 31.28 + f64::from(i) * 1e-6,
        longitude: 121.21 - f64::from(i) * 1e-6,
        altitude: 4.5 + f64::from(i),
        position_covariance: cov,
        position_covariance_type: 2,
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn cloud_json(c: &PointCloud2) -> serde_json::Value {
    serde_json::json!({
        "stamp_sec": c.header.stamp.sec, "stamp_nanosec": c.header.stamp.nanosec, "frame_id": c.header.frame_id,
        "height": c.height, "width": c.width,
        "fields": c.fields.iter().map(|f| serde_json::json!({"name": f.name, "offset": f.offset, "datatype": f.datatype, "count": f.count})).collect::<Vec<_>>(),
        "is_bigendian": c.is_bigendian, "point_step": c.point_step, "row_step": c.row_step, "is_dense": c.is_dense,
        "data_len": c.data.len(), "data_sha256": hex(&Sha256::digest(&c.data)),
    })
}

fn fix_json(f: &NavSatFix) -> serde_json::Value {
    serde_json::json!({
        "stamp_sec": f.header.stamp.sec, "stamp_nanosec": f.header.stamp.nanosec, "frame_id": f.header.frame_id,
        "status": f.status.status, "service": f.status.service, "latitude": f.latitude, "longitude": f.longitude,
        "altitude": f.altitude, "position_covariance": f.position_covariance.to_vec(),
        "position_covariance_type": f.position_covariance_type,
    })
}

fn lines(out: &[u8]) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(out).lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

fn topic(name: &str) -> String {
    format!("/interop/{name}_{}", std::process::id())
}

fn context(chunk_bytes: usize) -> GraphContext {
    GraphContext::builder().backend(Backend::Dds).dds(DdsConfig { chunk_bytes, ..DdsConfig::default() }).build()
}

/// Publish `msgs` to a Cyclone subscriber; return what it printed.
///
/// Publishing starts only once both sides have matched: our writer counts the Cyclone
/// reader, and the peer prints `{"event": "writer_matched"}` once its reader knows our
/// writer (a volatile reliable reader drops what was written before that).
fn to_cyclone<T: tjy_msgs::RosMessage>(
    ctx: &GraphContext,
    kind: &str,
    name: &str,
    msgs: Vec<T>,
) -> Vec<serde_json::Value> {
    use std::io::BufRead;
    let t = topic(name);
    let mut child = peer()
        .args([
            "sub",
            "--type",
            kind,
            "--topic",
            &format!("rt{t}"),
            "--count",
            &msgs.len().to_string(),
            "--timeout",
            "60",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start cyclone subscriber");
    let stdout = child.stdout.take().expect("peer stdout");
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let node = ctx.node("interop_pub").build().expect("node");
    let p = node.publisher::<T>(&t, Qos::reliable(16)).expect("publisher");
    let deadline = std::time::Instant::now() + Duration::from_secs(50);
    let mut printed = Vec::new();
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        assert!(!left.is_zero(), "the Cyclone reader never matched our writer");
        let line = rx.recv_timeout(left).expect("cyclone subscriber ended before matching");
        if line.contains("writer_matched") {
            break;
        }
        printed.push(line);
    }
    // Cyclone matches the topic only, not our chunk side-topic, so wait on the topic.
    while p.subscriber_count() < 1 {
        assert!(std::time::Instant::now() < deadline, "our writer never matched the Cyclone reader");
        std::thread::sleep(Duration::from_millis(20));
    }
    for m in msgs {
        p.publish(m).expect("publish");
    }
    let status = child.wait().expect("cyclone subscriber");
    reader.join().expect("stdout reader");
    printed.extend(rx.try_iter());
    let out = printed.join("\n");
    assert!(status.success(), "cyclone subscriber failed: {out}");
    lines(out.as_bytes())
}

#[test]
fn cyclone_receives_our_pointclouds_byte_identical() {
    let ctx = context(DdsConfig::default().chunk_bytes);
    let sent: Vec<_> = (0..3).map(|i| cloud(i, 1000)).collect();
    let want: Vec<_> = sent.iter().map(cloud_json).collect();
    assert_eq!(to_cyclone(&ctx, "pointcloud2", "cloud_out", sent), want);
}

#[test]
fn cyclone_receives_a_large_whole_pointcloud() {
    // 200k points = 3.2 MB, sent whole (chunking off), as a plain ROS 2 graph needs it.
    let ctx = context(0);
    let sent = vec![cloud(5, 200_000)];
    let want: Vec<_> = sent.iter().map(cloud_json).collect();
    assert_eq!(to_cyclone(&ctx, "pointcloud2", "big_out", sent), want);
}

#[test]
fn cyclone_receives_our_navsatfix() {
    let ctx = context(DdsConfig::default().chunk_bytes);
    let sent: Vec<_> = (0..3).map(fix).collect();
    let want: Vec<_> = sent.iter().map(fix_json).collect();
    assert_eq!(to_cyclone(&ctx, "navsatfix", "fix_out", sent), want);
}

/// Subscribe, let Cyclone publish `count` samples, return (ours decoded, theirs printed).
fn from_cyclone<T: tjy_msgs::RosMessage>(
    kind: &str,
    name: &str,
    count: usize,
    points: usize,
) -> (Vec<T>, Vec<serde_json::Value>) {
    let ctx = context(DdsConfig::default().chunk_bytes);
    let t = topic(name);
    let node = ctx.node("interop_sub").build().expect("node");
    let mut sub = node.subscriber::<T>(&t, Qos::reliable(16)).expect("subscriber");
    let child = peer()
        .args(["pub", "--type", kind, "--topic", &format!("rt{t}"), "--count", &count.to_string()])
        .args(["--points", &points.to_string(), "--wait", "30", "--interval", "0.05", "--linger", "3"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start cyclone publisher");
    let mut got = Vec::new();
    while got.len() < count {
        match sub.recv_timeout(Duration::from_secs(40)).expect("recv") {
            Some(s) => got.push(s.into_owned()),
            None => break,
        }
    }
    let out = child.wait_with_output().expect("cyclone publisher");
    assert!(out.status.success());
    assert_eq!(sub.stats().malformed, 0);
    (got, lines(&out.stdout))
}

#[test]
fn we_receive_cyclone_pointclouds_byte_identical() {
    let (got, theirs) = from_cyclone::<PointCloud2>("pointcloud2", "cloud_in", 3, 20_000);
    let expect: Vec<_> = (0..3).map(|i| cloud(i, 20_000)).collect();
    assert_eq!(got, expect);
    assert_eq!(got.iter().map(cloud_json).collect::<Vec<_>>(), theirs);
}

#[test]
fn we_receive_cyclone_navsatfix() {
    let (got, theirs) = from_cyclone::<NavSatFix>("navsatfix", "fix_in", 3, 0);
    assert_eq!(got, (0..3).map(fix).collect::<Vec<_>>());
    assert_eq!(got.iter().map(fix_json).collect::<Vec<_>>(), theirs);
}
