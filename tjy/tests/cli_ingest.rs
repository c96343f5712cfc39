//! `tjy ingest`: every real file in `shared/data/las`, `shared/data/pcd` (recursively) and
//! `shared/data/kitti` goes to PLY with its point count and positions kept; several inputs
//! concatenate; the cloud goes into a bag as one PointCloud2 and onto a topic that a late
//! subscriber still receives; an Ouster capture becomes one organised PointCloud2 per
//! frame; bad input is a named error and a non-zero exit.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use tjy_msgs::{PointCloud2, RosMessage};

fn tjy() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tjy"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_cli_ingest_{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("tmp dir");
    d.join(name)
}

fn files(dir: &Path, exts: &[&str], out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).expect("read_dir") {
        let p = e.expect("entry").path();
        if p.is_dir() {
            files(&p, exts, out);
        } else if p.extension().is_some_and(|x| exts.iter().any(|e| x.eq_ignore_ascii_case(e))) {
            out.push(p);
        }
    }
}

fn ingest_json(args: &[&std::ffi::OsStr]) -> serde_json::Value {
    let out = tjy().arg("ingest").args(args).arg("--json").output().expect("tjy ingest");
    assert!(out.status.success(), "tjy ingest {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("json")
}

#[test]
fn every_shared_file_keeps_its_count_through_ply() {
    let d = tjy_graph::testing::data_dir();
    let mut inputs = Vec::new();
    files(&d.join("las"), &["las", "laz", "pcd"], &mut inputs);
    files(&d.join("pcd"), &["pcd"], &mut inputs);
    files(&d.join("kitti"), &["bin"], &mut inputs);
    inputs.sort();
    assert!(inputs.len() >= 70, "found {} files", inputs.len());
    let ply = tmp("x.ply");
    for f in &inputs {
        let direct = tjy_cloud::read(f).unwrap_or_else(|e| panic!("{e}"));
        let v = ingest_json(&[f.as_os_str(), "--out".as_ref(), ply.as_os_str()]);
        assert_eq!(v["points"].as_u64(), Some(direct.len() as u64), "{}", f.display());
        let back = tjy_cloud::read(&ply).expect("read the PLY back");
        assert_eq!(back.len(), direct.len(), "{}", f.display());
        // Positions are written as float64: exact, NaN pixels included.
        assert!(
            back.xyz
                .iter()
                .zip(&direct.xyz)
                .all(|(a, b)| (0..3).all(|k| a[k] == b[k] || (a[k].is_nan() && b[k].is_nan()))),
            "{}: positions changed",
            f.display()
        );
        assert_eq!(back.label, direct.label, "{}", f.display());
    }
    let _ = std::fs::remove_file(&ply);
}

#[test]
fn inputs_concatenate_and_missing_attributes_are_filled() {
    let d = tjy_graph::testing::data_dir();
    let las = d.join("las/lidR/MixedConifer.laz");
    let pcd = d.join("pcd/pcl/bun0.pcd");
    let out = tmp("cat.pcd");
    let v = ingest_json(&[las.as_os_str(), pcd.as_os_str(), "--out".as_ref(), out.as_os_str()]);
    assert_eq!(v["points"].as_u64(), Some(37_657 + 397));
    let fields: Vec<&str> = v["fields"].as_array().expect("fields").iter().filter_map(|f| f.as_str()).collect();
    for want in ["label", "normals", "treeID", "curvature"] {
        assert!(fields.contains(&want), "{want} in {fields:?}");
    }
    let c = tjy_cloud::read(&out).expect("read back");
    let labels = c.label.expect("labels");
    assert!(labels[37_657..].iter().all(|l| *l == tjy_cloud::label::IGNORE), "PCD points get label 255");
    assert!(c.normals.expect("normals")[..37_657].iter().all(|n| n[0].is_nan()), "LAS points get NaN normals");
    let _ = std::fs::remove_file(&out);
}

#[test]
fn to_bag_writes_one_pointcloud2() {
    let d = tjy_graph::testing::data_dir();
    let f = d.join("kitti/velodyne/000008.bin");
    let bag = tmp("bag");
    let _ = std::fs::remove_dir_all(&bag);
    ingest_json(&[f.as_os_str(), "--to-bag".as_ref(), bag.as_os_str(), "--topic".as_ref(), "/kitti/points".as_ref()]);
    let r = tjy_graph::bag::BagReader::open(&bag).expect("bag");
    let topics = r.topics();
    assert_eq!(topics.len(), 1);
    assert_eq!(
        (topics[0].name.as_str(), topics[0].type_name.as_str()),
        ("/kitti/points", "sensor_msgs/msg/PointCloud2")
    );
    let m = r.messages().next().expect("one message");
    let msg = PointCloud2::from_cdr(&m.data).expect("decodes");
    let back = tjy_cloud::from_pointcloud2(&msg).expect("valid cloud");
    let direct = tjy_cloud::read(&f).expect("read");
    assert_eq!(back.xyz, direct.xyz);
    assert_eq!(back.intensity, direct.intensity);
    let _ = std::fs::remove_dir_all(&bag);
}

#[test]
fn an_ouster_capture_becomes_one_organised_pointcloud2_per_frame() {
    let d = tjy_graph::testing::data_dir().join("bags/ouster");
    let pcap = d.join("OS-0-32-U1_v2.2.0_1024x10.pcap");
    let bag = tmp("ouster_bag");
    let ply = tmp("ouster.ply");
    let _ = std::fs::remove_dir_all(&bag);
    // The metadata is found beside the capture (NAME.json).
    let v = ingest_json(&[
        pcap.as_os_str(),
        "--out".as_ref(),
        ply.as_os_str(),
        "--to-bag".as_ref(),
        bag.as_os_str(),
        "--topic".as_ref(),
        "/ouster/points".as_ref(),
        "--frame".as_ref(),
        "os_sensor".as_ref(),
    ]);
    assert_eq!(v["points"].as_u64(), Some(32_768), "{v}");
    assert_eq!(v["organised"]["width"].as_u64(), Some(1024));
    assert_eq!(v["messages"].as_u64(), Some(1));
    let o = &v["inputs"][0]["ouster"];
    assert_eq!((o["profile"].as_str(), o["frames"].as_u64()), (Some("RNG19_RFL8_SIG16_NIR16_DUAL"), Some(1)), "{o}");
    assert_eq!(o["capture"]["lidar_packets"].as_u64(), Some(64));
    assert_eq!(tjy_cloud::read(&ply).expect("ply").len(), 32_768);
    let r = tjy_graph::bag::BagReader::open(&bag).expect("bag");
    let msgs: Vec<_> = r.messages().collect();
    assert_eq!(msgs.len(), 1);
    let msg = PointCloud2::from_cdr(&msgs[0].data).expect("decodes");
    assert_eq!((msg.width, msg.height, msg.header.frame_id.as_str()), (1024, 32, "os_sensor"));
    let names: Vec<&str> = msg.fields.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["x", "y", "z", "intensity", "t", "ring", "range", "reflectivity", "near_ir"]);
    // Stamped with the capture's record time of the frame (2021-10-28), logged at it.
    let stamp = msg.header.stamp.as_nanos();
    assert!((1_635_000_000_000_000_000..1_636_000_000_000_000_000).contains(&stamp), "{stamp}");
    assert_eq!(msgs[0].log_time_ns as i64, stamp);
    let cloud = tjy_cloud::from_pointcloud2(&msg).expect("valid cloud");
    let returns = cloud.xyz.iter().filter(|p| p[0].is_finite()).count();
    assert!((20_000..32_768).contains(&returns), "{returns} points with a return");
    // Another metadata than the capture's sensor: a named error, a failing exit.
    let wrong = tmp("wrong_meta.json");
    let text = std::fs::read_to_string(d.join("OS-0-32-U1_v2.2.0_1024x10.json")).expect("metadata");
    std::fs::write(&wrong, text.replace("992137000142", "992137000999")).expect("write");
    let _ = std::fs::remove_dir_all(&bag);
    let out = tjy()
        .arg("ingest")
        .arg(&pcap)
        .arg("--ouster-meta")
        .arg(&wrong)
        .args(["--to-bag".as_ref(), bag.as_os_str(), "--topic".as_ref(), "/ouster/points".as_ref()])
        .output()
        .expect("tjy");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("another sensor session") && err.contains("992137000999"), "{err}");
    assert!(!bag.exists(), "the half-written bag is removed");
}

#[test]
fn a_ros1_bag_of_ouster_packets_becomes_organised_frames() {
    let bag = tjy_graph::testing::data_dir().join("bags/ouster/512x10_raw.bag");
    let ply = tmp("ouster_ros1.ply");
    // The metadata comes from the bag's own /os_node0/metadata topic.
    let v = ingest_json(&[bag.as_os_str(), "--out".as_ref(), ply.as_os_str()]);
    assert_eq!(v["points"].as_u64(), Some(65_536), "{v}");
    assert_eq!((v["organised"]["width"].as_u64(), v["organised"]["height"].as_u64()), (Some(512), Some(128)));
    let o = &v["inputs"][0]["ouster"];
    assert_eq!((o["profile"].as_str(), o["prod_line"].as_str()), (Some("RNG15_RFL8_NIR8"), Some("OS-0-128")), "{o}");
    assert!(o["metadata"].as_str().is_some_and(|m| m.ends_with(":/os_node0/metadata")), "{o}");
    assert_eq!(o["capture"]["lidar_packets"].as_u64(), Some(32));
    // A ROS 1 bag of neither Ouster packets nor clouds is refused by name.
    let other = tmp("not_ouster.bag");
    std::fs::write(&other, b"#ROSBAG V2.0\n").expect("write");
    let out = tjy().arg("ingest").arg(&other).arg("--out").arg(&ply).output().expect("tjy");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("without Ouster lidar packets or PointCloud2 messages"), "{err}");
}

#[test]
fn publish_reaches_a_late_subscriber() {
    let d = tjy_graph::testing::data_dir();
    let f = d.join("pcd/pcl/lamppost.pcd");
    let topic = format!("/cli_ingest/late_{}", std::process::id());
    let mut publisher = tjy()
        .arg("ingest")
        .arg(&f)
        .args(["--publish", &topic, "--transport", "dds", "--wait", "0", "--linger", "20"])
        .stdout(Stdio::null())
        .spawn()
        .expect("publisher");
    // The subscriber starts after the message was sent: transient local delivers it.
    std::thread::sleep(std::time::Duration::from_secs(2));
    let echo = tjy()
        .args(["topic", "echo", &topic, "--transport", "dds", "--qos", "transient_local", "--count", "1"])
        .args(["--json", "--timeout", "15"])
        .output()
        .expect("echo");
    let _ = publisher.kill();
    let _ = publisher.wait();
    assert!(echo.status.success(), "echo: {}", String::from_utf8_lossy(&echo.stderr));
    let v: serde_json::Value = serde_json::from_slice(&echo.stdout).expect("json");
    assert_eq!(v["width"].as_u64(), Some(1771));
}

#[test]
fn bad_input_is_a_named_error_and_a_failing_exit() {
    let d = tjy_graph::testing::data_dir();
    let whole = std::fs::read(d.join("las/laspy/simple.las")).expect("las");
    let cut = tmp("cut.las");
    std::fs::write(&cut, &whole[..whole.len() / 2]).expect("write");
    let out = tjy().arg("ingest").arg(&cut).args(["--out"]).arg(tmp("never.ply")).output().expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cut.las") && err.contains("points"), "{err}");
    let pcd = tmp("bad.pcd");
    std::fs::write(&pcd, b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nDATA ascii\n1 2 3\n1 x 3\n")
        .expect("write");
    let out = tjy().arg("ingest").arg(&pcd).output().expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.pcd: line 8"), "{err}");
    assert!(!tmp("never.ply").exists());
}

/// `tjy ingest --drive`: a drive bag georeferenced through lidar_ingest's core into a
/// LAS file that reads back with the same count and the per-point time, scanner and ring.
#[test]
fn drive_bag_georeferenced_into_las() {
    let bag = tjy_graph::testing::workspace_root().join("bags/demo_drive");
    let las = tmp("drive.las");
    let v = ingest_json(&[
        "--drive".as_ref(),
        bag.as_os_str(),
        "--map-origin".as_ref(),
        "31.2865,121.215,4.0".as_ref(),
        "--out".as_ref(),
        las.as_os_str(),
    ]);
    let n = v["points"].as_u64().expect("points");
    assert!(n > 360_000, "{v}");
    let back = ingest_json(&[las.as_os_str()]);
    assert_eq!(back["points"].as_u64(), Some(n), "{back}");
    let fields = back["fields"].to_string();
    for f in ["intensity", "t", "scanner", "ring"] {
        assert!(fields.contains(f), "{f} missing from {fields}");
    }
    // A bad origin is a named error, not a run.
    let out = tjy()
        .args(["ingest", "--drive"])
        .arg(&bag)
        .args(["--map-origin", "91,0,0", "--out"])
        .arg(tmp("never.ply"))
        .output()
        .expect("tjy");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("LAT,LON,ALT"), "{}", String::from_utf8_lossy(&out.stderr));
}
