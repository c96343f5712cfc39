//! The `ouster_driver` node live: the real OS-0-32 capture's datagrams (lidar and IMU)
//! are sent over UDP to the node as a sensor sends them, with a stray datagram of the
//! wrong size among them; the node publishes one organised PointCloud2 per rotation, and
//! its points equal `tjy ingest`'s decoding of the same capture (tjy_cloud::io::ouster).

use std::net::UdpSocket;
use std::path::PathBuf;
use std::time::Duration;
use tjy_graph::launch::Stop;
use tjy_graph::params::Params;
use tjy_graph::{Backend, GraphContext, Qos};
use tjy_msgs::PointCloud2;

fn data() -> PathBuf {
    tjy_graph::testing::data_dir().join("bags/ouster")
}

/// The capture's UDP datagrams: (destination port, payload), in order.
fn datagrams(pcap: &[u8]) -> Vec<(u16, Vec<u8>)> {
    let mut out = Vec::new();
    let mut at = 24;
    while at + 16 <= pcap.len() {
        let incl = u32::from_le_bytes([pcap[at + 8], pcap[at + 9], pcap[at + 10], pcap[at + 11]]) as usize;
        let frame = &pcap[at + 16..at + 16 + incl];
        // Ethernet (14) + IPv4 without options (20) + UDP (8).
        let port = u16::from_be_bytes([frame[36], frame[37]]);
        out.push((port, frame[42..].to_vec()));
        at += 16 + incl;
    }
    out
}

/// Runs the driver with `extra` params, sends it the capture's datagrams and returns the
/// one rotation it publishes, with the datagrams sent.
fn drive(extra: &str) -> (PointCloud2, Vec<(u16, Vec<u8>)>) {
    let (pcap, meta) = (data().join("OS-0-32-U1_v2.2.0_1024x10.pcap"), data().join("OS-0-32-U1_v2.2.0_1024x10.json"));
    // A free port for the node (the metadata's 7502 may be taken on a shared machine).
    let port = UdpSocket::bind("127.0.0.1:0").expect("probe").local_addr().expect("addr").port();
    let ctx = GraphContext::with_backend(Backend::Inproc);
    let yaml = format!(
        "metadata: {}\nbind: 127.0.0.1\nport: {port}\nxyz_f32: false\nidle_flush_s: 0.3\n{extra}",
        meta.display()
    );
    let params = Params::from_mapping(serde_yaml::from_str(&yaml).expect("params"));
    let node = ctx.node("ouster_driver").params(params).build().expect("node");
    let listener = ctx.node("listener").build().expect("listener");
    let mut sub = listener.subscriber::<PointCloud2>("/ouster/points", Qos::reliable(8)).expect("subscriber");
    let stop = Stop::new();
    let kind = tjy_lidar_ingest::ouster::kind();
    let driver = {
        let stop = stop.clone();
        std::thread::spawn(move || (kind.run)(&node, &stop).map_err(|e| e.to_string()))
    };
    std::thread::sleep(Duration::from_millis(300));
    let tx = UdpSocket::bind("127.0.0.1:0").expect("sender");
    let bytes = std::fs::read(&pcap).expect("capture");
    let all = datagrams(&bytes);
    for (i, (_, payload)) in all.iter().enumerate() {
        // Every datagram to the lidar port, IMU packets included (a sensor sends those to
        // another port; here they are strays the node must skip), and one truncated.
        tx.send_to(payload, ("127.0.0.1", port)).expect("send");
        if i == 5 {
            tx.send_to(&payload[..100], ("127.0.0.1", port)).expect("send");
        }
        std::thread::sleep(Duration::from_micros(300));
    }
    // One rotation in the capture: it is published after the idle flush.
    let sample = sub.recv_timeout(Duration::from_secs(10)).expect("recv").expect("a cloud within 10 s");
    let msg = sample.into_owned();
    stop.stop();
    driver.join().expect("driver thread").expect("driver ran");
    (msg, all)
}

fn capture_frames() -> Vec<tjy_cloud::io::ouster::FrameCloud> {
    let (pcap, meta) = (data().join("OS-0-32-U1_v2.2.0_1024x10.pcap"), data().join("OS-0-32-U1_v2.2.0_1024x10.json"));
    tjy_cloud::io::ouster::read_frames(&pcap, &meta, tjy_cloud::io::ouster::Returns::First).expect("capture").0
}

#[test]
fn live_packets_become_the_clouds_a_capture_of_them_gives() {
    let before = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).expect("clock").as_nanos() as i64;
    let (msg, all) = drive("");
    assert_eq!((msg.width, msg.height, msg.header.frame_id.as_str()), (1024, 32, "os_sensor"));
    let live = tjy_cloud::from_pointcloud2(&msg).expect("cloud");
    let frames = capture_frames();
    let file = &frames[0].0;
    assert_eq!(live.len(), file.len());
    for (a, b) in live.xyz.iter().zip(&file.xyz) {
        assert!(a.iter().zip(b).all(|(x, y)| x == y || (x.is_nan() && y.is_nan())), "{a:?} vs {b:?}");
    }
    assert_eq!(live.intensity, file.intensity);
    assert_eq!(sample_count(&all), 64, "the capture's lidar packets");
    // ros_time: stamped on arrival, by the node clock.
    let stamp = msg.header.stamp.as_nanos();
    assert!(stamp >= before && stamp < before + 60_000_000_000, "stamp {stamp}, test began at {before}");
}

#[test]
fn sensor_time_stamps_the_rotation_with_its_first_columns_time() {
    let (msg, _) = drive("timestamp_mode: sensor\nsensor_time_offset_s: -37\n");
    let live = tjy_cloud::from_pointcloud2(&msg).expect("cloud");
    let frames = capture_frames();
    assert_eq!(live.xyz.len(), frames[0].0.xyz.len());
    // The capture's frame decoded again, without its capture time: the sensor's clock.
    let (pcap, meta) = (data().join("OS-0-32-U1_v2.2.0_1024x10.pcap"), data().join("OS-0-32-U1_v2.2.0_1024x10.json"));
    let info = tjy_cloud::io::ouster::SensorInfo::read(&meta).expect("meta");
    let mut dec = tjy_cloud::io::ouster::Decoder::new(&info);
    for (port, payload) in datagrams(&std::fs::read(&pcap).expect("capture")) {
        if port == 7502 {
            dec.push(&payload, 0);
        }
    }
    let f = dec.flush().into_iter().next().expect("a frame");
    let want = tjy_cloud::io::ouster::sensor_stamp(&f) as i64 - 37_000_000_000;
    assert!(tjy_cloud::io::ouster::sensor_stamp(&f) > 0);
    let stamp = msg.header.stamp.as_nanos();
    assert_eq!(stamp, want);
}

#[test]
fn a_bad_timestamp_mode_is_named() {
    let ctx = GraphContext::with_backend(Backend::Inproc);
    let meta = data().join("OS-0-32-U1_v2.2.0_1024x10.json");
    for (extra, want) in
        [("timestamp_mode: gps", "'gps'"), ("timestamp_mode: sensor\nsensor_time_offset_s: 1e9", "out of range")]
    {
        let yaml = format!("metadata: {}\nbind: 127.0.0.1\nport: 1\n{extra}\n", meta.display());
        let params = Params::from_mapping(serde_yaml::from_str(&yaml).expect("params"));
        let node = ctx.node("ouster_driver").params(params).build().expect("node");
        let e = (tjy_lidar_ingest::ouster::kind().run)(&node, &Stop::new()).expect_err("a bad param");
        assert!(e.to_string().contains(want), "{e}");
    }
}

fn sample_count(all: &[(u16, Vec<u8>)]) -> usize {
    all.iter().filter(|(p, _)| *p == 7502).count()
}
