//! `lidar_ingest` as a node in a launch file, fed by the shipped `bags/demo_drive`: over
//! iceoryx2 and over DDS it publishes the same tiles, byte for byte, as the offline run of
//! the same core on the same bag (the node depends on message stamps, not on arrival).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tjy_graph::bag::BagReader;
use tjy_lidar_ingest::geo::MapOrigin;
use tjy_lidar_ingest::offline::{self, Topics};
use tjy_lidar_ingest::IngestConfig;
use tjy_msgs::{PointCloud2, RosMessage};

fn repo() -> PathBuf {
    tjy_graph::testing::workspace_root()
}

fn origin() -> MapOrigin {
    // The test world's origin (bags/demo_truth/world.json).
    let w: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(repo().join("bags/demo_truth/world.json")).expect("world.json"))
            .expect("json");
    let g = &w["geo"];
    MapOrigin {
        latitude_deg: g["latitude_deg"].as_f64().expect("lat"),
        longitude_deg: g["longitude_deg"].as_f64().expect("lon"),
        altitude_m: g["altitude_m"].as_f64().expect("alt"),
    }
}

fn lines(p: &Path) -> usize {
    std::fs::read_to_string(p).unwrap_or_default().lines().filter(|l| l.contains("\"frame\"")).count()
}

/// Run the graph; return the recorded `/lidar/cloud` messages.
fn run_graph(transport: &str, domain: u32, expect_tiles: usize) -> Vec<PointCloud2> {
    let dir = std::env::temp_dir().join(format!("tjy_ingest_graph_{transport}_{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::create_dir_all(&dir).expect("tmp");
    let o = origin();
    let out = dir.join("listener.jsonl");
    let q = |p: &Path| serde_json::to_string(&p.display().to_string()).expect("path");
    let text = format!(
        "transport: {transport}\nshutdown_timeout_s: 5\nbag_play: {{ path: {bag}, rate: 2.0 }}\n\
         bag_record: {{ dir: {rec}, topics: ['/lidar/cloud:sensor_msgs/msg/PointCloud2'] }}\nnodes:\n  - node: lidar_ingest\n    name: ingest\n    \
         params:\n      idle_flush_s: 1.0\n      ingest: {{ map_origin: {{ latitude_deg: {}, longitude_deg: {}, altitude_m: {} }} }}\n  \
         - node: test_listener\n    name: listener\n    params: {{ topic: /lidar/cloud, output: {out} }}\n",
        o.latitude_deg,
        o.longitude_deg,
        o.altitude_m,
        bag = q(&repo().join("bags/demo_drive")),
        rec = q(&dir.join("rec")),
        out = q(&out),
    );
    let file = dir.join("ingest.launch.yaml");
    std::fs::write(&file, text).expect("launch file");
    let mut child = Command::new(env!("CARGO_BIN_EXE_tjy"))
        .arg("launch")
        .arg(&file)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .env("TJY_SHM_DOMAIN", format!("tjy_ingest_{transport}_{}", std::process::id()))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("tjy launch");
    let end = Instant::now() + Duration::from_secs(90);
    while lines(&out) < expect_tiles {
        if Instant::now() > end {
            let _ = child.kill();
            let o = child.wait_with_output().expect("output");
            panic!(
                "{transport}: {} of {expect_tiles} tiles after 90 s\n{}",
                lines(&out),
                String::from_utf8_lossy(&o.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let o = child.wait_with_output().expect("launcher");
    assert!(o.status.success(), "{transport}: launcher failed\n{}", String::from_utf8_lossy(&o.stderr));
    let reader = BagReader::open(&dir.join("rec")).expect("recorded bag");
    let clouds: Vec<PointCloud2> = reader
        .messages()
        .filter(|m| &*m.topic == "/lidar/cloud")
        .map(|m| PointCloud2::from_cdr(&m.data).expect("cloud decodes"))
        .collect();
    std::fs::remove_dir_all(&dir).ok();
    clouds
}

#[test]
fn node_over_iceoryx2_and_dds_matches_the_offline_run() {
    let cfg = IngestConfig { map_origin: Some(origin()), ..IngestConfig::default() };
    let (tiles, _) =
        offline::ingest_bag(&repo().join("bags/demo_drive"), cfg.clone(), &Topics::default()).expect("offline run");
    let want: Vec<PointCloud2> = tiles.iter().map(|t| t.to_cloud(&cfg.map_frame, cfg.xyz_f32)).collect();
    assert!(want.len() >= 3, "{} tiles", want.len());
    let pid = std::process::id();
    for (transport, domain) in [("iceoryx2", 0), ("dds", 100 + pid % 100)] {
        let got = run_graph(transport, domain, want.len());
        assert_eq!(got.len(), want.len(), "{transport}: tile count");
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert_eq!(g.header, w.header, "{transport}: tile {i} header");
            assert_eq!(g.fields, w.fields, "{transport}: tile {i} fields");
            assert!(g.data == w.data, "{transport}: tile {i} ({} points) differs from the offline run", w.width);
        }
    }
}
