//! The `fuser` node in a graph (inproc): laser and image tiles in (with unusable messages
//! among them), after the idle period one fusion out — the fused cloud, the report and
//! `map → uav_map` on `/tf`, identical to the library's `fuse()` on the same points — and
//! late subscribers still get all three (transient local); a later unusable message starts
//! nothing, a later tile a new fusion of everything.

#![allow(clippy::unwrap_used)]

mod common;

use std::time::{Duration, Instant};

use tjy_cloud::{from_pointcloud2, to_pointcloud2, Cloud, XyzType};
use tjy_fuser::node::FuserParams;
use tjy_fuser::transform::{rotation_difference_rad, translation_difference_m};
use tjy_fuser::{fuse, NoClock, FUSED_FROM};
use tjy_graph::launch::{self, Stop};
use tjy_graph::Qos;
use tjy_msgs::{CloudLayout, Header, PointCloud2, PointField, RegistrationReport, TFMessage, Time};

/// `c` cut into `n` consecutive tiles.
fn tiles(c: &Cloud, n: usize) -> Vec<Cloud> {
    let per = c.len().div_ceil(n);
    (0..n)
        .map(|k| {
            let mut t = c.clone();
            t.retain_indices(|i| i / per == k);
            t
        })
        .collect()
}

fn wait_for<T>(what: &str, secs: u64, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The fuser node (`params`: YAML lines under `params:`) on its own thread, and a tester
/// node with publishers of its inputs and a subscriber of its report, matched.
struct Rig {
    stop: Stop,
    node: std::thread::JoinHandle<launch::NodeReport>,
    me: tjy_graph::Node,
    laser: tjy_graph::Publisher<PointCloud2>,
    uav: tjy_graph::Publisher<PointCloud2>,
    report_sub: tjy_graph::Subscriber<RegistrationReport>,
}

fn rig(tag: &str, params: &str) -> Rig {
    let text = format!(
        "transport: inproc\ncomposition: single_process\nnodes:\n  - node: fuser\n    name: fuser\n    params:\n{params}"
    );
    let kinds = [tjy_fuser::node::kind()];
    let l = launch::parse(&std::env::temp_dir().join(format!("{tag}.launch.yaml")), &text, &kinds).unwrap();
    let ctx = l.context();
    let stop = Stop::new();
    let (node_ctx, node_stop, resolved, kind) = (ctx.clone(), stop.clone(), l.nodes[0].clone(), kinds[0]);
    let node = std::thread::spawn(move || launch::run_single_node(&kind, &resolved, &node_ctx, &node_stop));
    let me = ctx.node("tester").build().unwrap();
    let laser = me.publisher::<PointCloud2>("/lidar/cloud_labeled", Qos::reliable(16)).unwrap();
    let uav = me.publisher::<PointCloud2>("/uav/cloud_labeled", Qos::reliable(16)).unwrap();
    let report_sub = me.subscriber::<RegistrationReport>("/fuser/report", Qos::transient_local(1)).unwrap();
    wait_for("the node's subscriptions", 30, || {
        (laser.subscriber_count() >= 1 && uav.subscriber_count() >= 1).then_some(())
    });
    Rig { stop, node, me, laser, uav, report_sub }
}

#[test]
fn fuses_tiles_once_idle_publishes_latched_outputs_and_skips_bad_input() {
    let target = common::corner_scene(1);
    let source = common::source_of(&target, &common::truth(), 0.01, 2);
    let Rig { stop, node: h, me, laser, uav, mut report_sub } = rig("fuser", "      idle_flush_s: 1.0\n");

    let stamp = |s: i32| Header { stamp: Time { sec: s, nanosec: 0 }, frame_id: "map".into() };
    // Unusable: no x/y/z; data shorter than its points; a tile in another frame.
    let no_xyz = CloudLayout::new().with("intensity", PointField::FLOAT32, 1).zeroed_cloud(stamp(1), 10);
    laser.publish(no_xyz.clone()).unwrap();
    let mut short = to_pointcloud2(&target, stamp(1), XyzType::F64);
    short.data.truncate(short.data.len() / 2);
    uav.publish(short).unwrap();
    let mut other_frame = to_pointcloud2(&source, stamp(1), XyzType::F64);
    let uav_tiles = tiles(&source, 2);
    let laser_tiles = tiles(&target, 3);
    for (k, t) in laser_tiles.iter().enumerate() {
        laser.publish(to_pointcloud2(t, stamp(10 + k as i32), XyzType::F64)).unwrap();
    }
    for t in &uav_tiles {
        let mut h = stamp(5);
        h.frame_id = "uav_map".into();
        uav.publish(to_pointcloud2(t, h, XyzType::F64)).unwrap();
    }
    other_frame.header.frame_id = "elsewhere".into();
    uav.publish(other_frame).unwrap();
    laser.publish(no_xyz).unwrap();

    let report = report_sub.recv_timeout(Duration::from_secs(300)).unwrap().expect("a report").into_owned();
    // Late subscribers get the latched outputs.
    let mut cloud_sub = me.subscriber::<PointCloud2>("/fused/cloud_labeled", Qos::transient_local(1)).unwrap();
    let mut tf_sub = me.subscriber::<TFMessage>("/tf", Qos::transient_local(1)).unwrap();
    let fused = cloud_sub.recv_timeout(Duration::from_secs(10)).unwrap().expect("the fused cloud").into_owned();
    let tf = tf_sub.recv_timeout(Duration::from_secs(10)).unwrap().expect("the transform").into_owned();
    // An unusable message later starts nothing: one fusion for one idle period.
    laser.publish(CloudLayout::new().with("x", PointField::FLOAT32, 1).zeroed_cloud(stamp(30), 3)).unwrap();
    assert!(report_sub.recv_timeout(Duration::from_millis(2500)).unwrap().is_none(), "a second fusion");
    // A tile arriving later is fused with everything before it.
    laser.publish(to_pointcloud2(&laser_tiles[0], stamp(20), XyzType::F64)).unwrap();
    let again = report_sub.recv_timeout(Duration::from_secs(300)).unwrap().expect("a second report").into_owned();
    assert_eq!(again.header, stamp(20));
    let json: serde_json::Value = serde_json::from_str(&again.report_json).unwrap();
    assert_eq!(json["points"]["target"], target.len() + laser_tiles[0].len());
    stop.stop();
    let rep = h.join().unwrap();
    assert_eq!(rep.last_exit, "ok");

    // The library on the same points (the tiles concatenated in order) gives the same.
    let params: FuserParams = serde_json::from_str("{}").unwrap();
    let offline = fuse(&source, &target, &params.fuse, &NoClock).unwrap();
    let t = offline.target_from_source;
    let (dr, dt) =
        (rotation_difference_rad(&t, &common::truth()).to_degrees(), translation_difference_m(&t, &common::truth()));
    println!("node fusion: rotation error {dr:.5} deg, translation error {:.3} mm", dt * 1e3);
    assert!(dr <= 0.01 && dt <= 0.01, "{dr} deg {dt} m");

    assert_eq!(report.header, stamp(12), "the latest input stamp, the laser frame");
    assert_eq!(report.child_frame_id, "uav_map");
    assert!(!report.degenerate, "{}", report.reason);
    let q = t.rotation.quaternion();
    let v = t.translation.vector;
    let tr = &report.transform;
    assert_eq!([tr.translation.x, tr.translation.y, tr.translation.z], [v.x, v.y, v.z]);
    assert_eq!([tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w], [q.i, q.j, q.k, q.w]);
    assert_eq!(report.curve_m, offline.report.fine[0].curve_m);
    let json: serde_json::Value = serde_json::from_str(&report.report_json).unwrap();
    assert_eq!(json["points"]["output"], target.len() + source.len());
    assert_eq!(json["fine"].as_array().unwrap().len(), 3, "all, road, façade");

    assert_eq!(tf.transforms.len(), 1);
    let ts = &tf.transforms[0];
    assert_eq!((ts.header.frame_id.as_str(), ts.child_frame_id.as_str()), ("map", "uav_map"));
    assert_eq!(ts.transform, report.transform);

    assert_eq!(fused.header.frame_id, "map");
    let out = from_pointcloud2(&fused).unwrap();
    assert_eq!(out.len(), target.len() + source.len());
    assert_eq!(out.xyz, offline.cloud.xyz);
    assert_eq!(out.label, offline.cloud.label);
    let from = out.extra(FUSED_FROM).expect("fused_from field");
    assert_eq!(from.values.iter().filter(|&&v| v == 1.0).count(), source.len());
}

/// With `map_voxel_m` each input is a voxel map: the same ground driven twice adds
/// nothing, so a long drive over the same streets keeps the node's memory bounded.
#[test]
fn a_voxel_map_keeps_one_point_per_voxel_across_tiles_and_repeats() {
    let target = common::corner_scene(1);
    let source = common::source_of(&target, &common::truth(), 0.01, 2);
    let Rig { stop, node: h, me: _me, laser, uav, mut report_sub } =
        rig("fuser_voxel", "      idle_flush_s: 1.0\n      map_voxel_m: 0.05\n");
    let header = |frame: &str| Header { stamp: Time { sec: 1, nanosec: 0 }, frame_id: frame.into() };
    // Two passes over the same ground.
    for _ in 0..2 {
        for t in tiles(&target, 3) {
            laser.publish(to_pointcloud2(&t, header("map"), XyzType::F64)).unwrap();
        }
    }
    uav.publish(to_pointcloud2(&source, header("uav_map"), XyzType::F64)).unwrap();
    let report = report_sub.recv_timeout(Duration::from_secs(300)).unwrap().expect("a report").into_owned();
    stop.stop();
    assert_eq!(h.join().unwrap().last_exit, "ok");
    let voxels = |c: &Cloud| {
        let mut seen = std::collections::HashSet::new();
        c.xyz.iter().filter(|p| seen.insert(tjy_cloud::voxel::voxel_key(**p, 0.05).unwrap().unwrap())).count()
    };
    let json: serde_json::Value = serde_json::from_str(&report.report_json).unwrap();
    let kept = voxels(&target);
    assert!(kept < target.len(), "the test scene is denser than the voxel");
    assert_eq!(json["points"]["target"], kept, "one point per 5 cm voxel, the second pass adding none");
    assert_eq!(json["points"]["source"], voxels(&source));
}
