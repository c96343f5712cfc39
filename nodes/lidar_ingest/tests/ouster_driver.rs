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

#[test]
fn live_packets_become_the_clouds_a_capture_of_them_gives() {
    let (pcap, meta) = (data().join("OS-0-32-U1_v2.2.0_1024x10.pcap"), data().join("OS-0-32-U1_v2.2.0_1024x10.json"));
    // A free port for the node (the metadata's 7502 may be taken on a shared machine).
    let port = UdpSocket::bind("127.0.0.1:0").expect("probe").local_addr().expect("addr").port();
    let ctx = GraphContext::with_backend(Backend::Inproc);
    let yaml =
        format!("metadata: {}\nbind: 127.0.0.1\nport: {port}\nxyz_f32: false\nidle_flush_s: 0.3\n", meta.display());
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
    assert_eq!((msg.width, msg.height, msg.header.frame_id.as_str()), (1024, 32, "os_sensor"));
    let live = tjy_cloud::from_pointcloud2(&msg).expect("cloud");
    let (frames, _, _) =
        tjy_cloud::io::ouster::read_frames(&pcap, &meta, tjy_cloud::io::ouster::Returns::First).expect("capture");
    let file = &frames[0].0;
    assert_eq!(live.len(), file.len());
    for (a, b) in live.xyz.iter().zip(&file.xyz) {
        assert!(a.iter().zip(b).all(|(x, y)| x == y || (x.is_nan() && y.is_nan())), "{a:?} vs {b:?}");
    }
    assert_eq!(live.intensity, file.intensity);
    assert_eq!(sample_count(&all), 64, "the capture's lidar packets");
}

fn sample_count(all: &[(u16, Vec<u8>)]) -> usize {
    all.iter().filter(|(p, _)| *p == 7502).count()
}
