//! The `reconstructor` node in a graph (inproc): a small labelled scene (a sloped road with
//! a dashed marking, a box building, three tree-like domes, a pole; far from the origin)
//! in two tiles, with unusable messages before it; after the idle period one
//! reconstruction out — every mesh topic, the assets, the lanes and the report,
//! latched for late subscribers, the meshes equal to the library's `reconstruct()` on the
//! same points, the output folder written — and the node keeps going: a later cloud (with
//! another unusable message before it) replaces the first and is reconstructed again.

#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant};

use tjy_cloud::{label, to_pointcloud2, Cloud, XyzType};
use tjy_graph::launch::{self, Stop};
use tjy_graph::Qos;
use tjy_msgs::{AssetArray, CloudLayout, Header, LabeledMesh, LaneArray, PointCloud2, PointField, StringMsg, Time};
use tjy_reconstructor::node::{from_labeled_mesh, ReconstructorParams, PARTS};
use tjy_reconstructor::reconstruct;

/// Where the scene lies (a georeferenced map far from its origin).
const OFF: [f64; 3] = [1200.0, -3400.0, 45.0];

fn push(out: &mut Cloud, p: [f64; 3], l: u8) {
    out.xyz.push([p[0] + OFF[0], p[1] + OFF[1], p[2] + OFF[2]]);
    out.label.get_or_insert_with(Vec::new).push(l);
}

/// The road (40 × 12 m, 2 % grade, every 0.1 m) with a dashed centre line (0.2 m wide,
/// every 0.05 m).
fn road() -> Cloud {
    let mut c = Cloud::default();
    let z = |x: f64| 0.02 * x;
    for i in 0..=400 {
        for j in 0..=120 {
            let (x, y) = (i as f64 * 0.1, j as f64 * 0.1 - 6.0);
            push(&mut c, [x, y, z(x)], label::ROAD_SURFACE);
        }
    }
    for i in 0..=600 {
        let x = 5.0 + i as f64 * 0.05;
        if (x - 5.0) % 6.0 < 3.0 {
            for j in 0..=4 {
                push(&mut c, [x, j as f64 * 0.05 - 0.1, z(x) + 0.002], label::ROAD_MARKING);
            }
        }
    }
    c
}

/// A box building (10 × 8 × 8 m, walls and roof every 0.25 m), three domes on trunks and
/// a 3 m pole.
fn objects() -> Cloud {
    let mut c = Cloud::default();
    let (x0, y0, w, d, h, s) = (10.0, 10.0, 10.0, 8.0, 8.0, 0.25);
    let (nw, nd, nh) = ((w / s) as usize, (d / s) as usize, (h / s) as usize);
    for k in 0..=nh {
        let z = k as f64 * s;
        for i in 0..=nw {
            let x = x0 + i as f64 * s;
            push(&mut c, [x, y0, z], label::BUILDING);
            push(&mut c, [x, y0 + d, z], label::BUILDING);
        }
        for j in 1..nd {
            let y = y0 + j as f64 * s;
            push(&mut c, [x0, y, z], label::BUILDING);
            push(&mut c, [x0 + w, y, z], label::BUILDING);
        }
    }
    for i in 1..nw {
        for j in 1..nd {
            push(&mut c, [x0 + i as f64 * s, y0 + j as f64 * s, h], label::BUILDING);
        }
    }
    for cx in [5.0, 20.0, 32.0] {
        let (cy, r, top, step) = (-10.0, 2.0, 7.0, 0.1);
        let n = (r / step) as i64;
        for i in -n..=n {
            for j in -n..=n {
                let (x, y) = (i as f64 * step, j as f64 * step);
                let d2 = x * x + y * y;
                if d2 <= r * r {
                    push(&mut c, [cx + x, cy + y, top - r + (r * r - d2).sqrt()], label::TREE);
                }
            }
        }
        let mut z = top - 0.5;
        while z > 0.0 {
            push(&mut c, [cx, cy, z], label::TREE);
            z -= 0.05;
        }
    }
    for k in 0..60 {
        for a in 0..6 {
            let t = a as f64 * std::f64::consts::TAU / 6.0;
            push(&mut c, [25.0 + 0.1 * t.cos(), 7.0 + 0.1 * t.sin(), k as f64 * 0.05], label::TRAFFIC_POLE);
        }
    }
    c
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

#[test]
fn reconstructs_tiles_once_idle_publishes_latched_outputs_and_skips_bad_input() {
    let out_dir = std::env::temp_dir().join(format!("tjy_recon_node_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out_dir);
    let text = format!(
        "transport: inproc\ncomposition: single_process\nnodes:\n  - node: reconstructor\n    name: recon\n    params:\n      \
         idle_flush_s: 1.0\n      out_dir: {}\n",
        out_dir.display()
    );
    let kinds = [tjy_reconstructor::node::kind()];
    let l = launch::parse(&std::env::temp_dir().join("recon.launch.yaml"), &text, &kinds).unwrap();
    let ctx = l.context();
    let stop = Stop::new();
    let (node_ctx, node_stop, resolved, kind) = (ctx.clone(), stop.clone(), l.nodes[0].clone(), kinds[0]);
    let h = std::thread::spawn(move || launch::run_single_node(&kind, &resolved, &node_ctx, &node_stop));

    let me = ctx.node("tester").build().unwrap();
    let cloud_pub = me.publisher::<PointCloud2>("/fused/cloud_labeled", Qos::reliable(16)).unwrap();
    let mut report_sub = me.subscriber::<StringMsg>("/recon/report", Qos::transient_local(1)).unwrap();
    wait_for("the node's subscription", 30, || (cloud_pub.subscriber_count() >= 1).then_some(()));

    let stamp = |s: i32| Header { stamp: Time { sec: s, nanosec: 0 }, frame_id: "map".into() };
    let (road, objects) = (road(), objects());
    // Unusable: no label field; data shorter than its points.
    let unlabelled = CloudLayout::new()
        .with("x", PointField::FLOAT32, 1)
        .with("y", PointField::FLOAT32, 1)
        .with("z", PointField::FLOAT32, 1)
        .zeroed_cloud(stamp(1), 10);
    cloud_pub.publish(unlabelled.clone()).unwrap();
    let mut short = to_pointcloud2(&objects, stamp(1), XyzType::F64);
    short.data.truncate(short.data.len() / 2);
    cloud_pub.publish(short).unwrap();
    cloud_pub.publish(to_pointcloud2(&road, stamp(10), XyzType::F64)).unwrap();
    cloud_pub.publish(to_pointcloud2(&objects, stamp(11), XyzType::F64)).unwrap();

    let report = report_sub.recv_timeout(Duration::from_secs(300)).unwrap().expect("a report").into_owned();
    let report: serde_json::Value = serde_json::from_str(&report.data).unwrap();
    println!("report: {}", serde_json::to_string(&report).unwrap());
    let all = Cloud::concat(vec![road.clone(), objects.clone()]);
    assert_eq!(report["input"]["tiles"], 2);
    assert_eq!(report["input"]["points"], all.len());
    assert_eq!(report["input"]["frame"], "map");
    let bad = report["input"]["skipped"].as_u64().unwrap() + report["input"]["malformed"].as_u64().unwrap();
    assert_eq!(bad, 2, "both unusable messages counted");
    assert_eq!(report["node"]["road_mesh"], "lod");
    assert!(report["node"]["write_error"].is_null(), "{}", report["node"]);

    // Late subscribers get every latched output.
    let meshes: Vec<LabeledMesh> = PARTS
        .iter()
        .map(|(part, _)| {
            let mut sub =
                me.subscriber::<LabeledMesh>(&format!("/recon/mesh/{part}"), Qos::transient_local(1)).unwrap();
            sub.recv_timeout(Duration::from_secs(10)).unwrap().unwrap_or_else(|| panic!("mesh {part}")).into_owned()
        })
        .collect();
    let mut assets_sub = me.subscriber::<AssetArray>("/recon/assets", Qos::transient_local(1)).unwrap();
    let assets = assets_sub.recv_timeout(Duration::from_secs(10)).unwrap().expect("assets").into_owned();
    let mut lanes_sub = me.subscriber::<LaneArray>("/recon/lanes", Qos::transient_local(1)).unwrap();
    let lanes = lanes_sub.recv_timeout(Duration::from_secs(10)).unwrap().expect("lanes").into_owned();

    // The library on the same points (the tiles concatenated in order) gives the same.
    let params: ReconstructorParams = serde_json::from_str("{}").unwrap();
    let offline = reconstruct(&all, &params.recon).unwrap();
    let expect = [&offline.road_lod, &offline.markings.mesh, &offline.buildings, &offline.vegetation, &offline.poles];
    for ((m, &(part, class)), want) in meshes.iter().zip(&PARTS).zip(expect) {
        m.check().unwrap();
        assert_eq!((m.name.as_str(), m.label), (part, class));
        assert_eq!(m.header, stamp(11), "{part}: the latest input stamp, the input frame");
        assert!(m.triangle_count() > 0, "{part} is empty");
        assert_eq!(m.normals.len(), m.positions.len());
        assert_eq!(m.colors.len(), 4 * m.vertex_count());
        let got = from_labeled_mesh(m);
        assert_eq!(got.triangles, want.triangles, "{part}");
        assert_eq!(got.vertices.len(), want.vertices.len(), "{part}");
        let worst = got
            .vertices
            .iter()
            .zip(&want.vertices)
            .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs()))
            .fold(0.0, f64::max);
        assert!(worst < 1e-4, "{part}: float32 offsets {worst} m off");
        println!("{part}: {} vertices, {} triangles, origin {:?}", m.vertex_count(), m.triangle_count(), m.origin);
    }
    assert_eq!(report["road_lod_triangles"], meshes[0].triangle_count());

    assert_eq!(assets.header, stamp(11));
    assert_eq!(assets.assets.len(), offline.assets.len());
    let count = |k: &str| assets.assets.iter().filter(|a| a.kind.starts_with(k)).count();
    assert_eq!(count("tree") + count("shrub"), 3, "{:?}", assets.assets);
    assert_eq!((count("building"), count("pole")), (1, 1), "{:?}", assets.assets);
    for (i, (a, b)) in assets.assets.iter().zip(&offline.assets).enumerate() {
        assert_eq!(a.id as usize, i);
        assert_eq!((a.label, a.kind.as_str(), a.template.as_str()), (b.class, b.kind.as_str(), b.template.as_str()));
        assert_eq!(
            [a.min.x, a.min.y, a.min.z, a.max.x, a.max.y, a.max.z],
            [b.min[0], b.min[1], b.min[2], b.max[0], b.max[1], b.max[2]]
        );
        assert_eq!([a.bottom_center.x, a.bottom_center.y, a.bottom_center.z], b.bottom_center);
    }
    let building = assets.assets.iter().find(|a| a.kind == "building").unwrap();
    assert!((building.max.z - OFF[2] - 8.0).abs() < 0.3, "{building:?}");
    // The lane graph is the offline reconstruction's, point for point.
    assert_eq!(lanes.lanes.len(), offline.lanes.lanes.len());
    for (a, b) in lanes.lanes.iter().zip(&offline.lanes.lanes) {
        assert_eq!((a.id, &a.successors), (b.id, &b.successors));
        let pts: Vec<[f64; 3]> = a.points.iter().map(|p| [p.x, p.y, p.z]).collect();
        assert_eq!(pts, b.points);
    }
    assert_eq!(lanes.header, stamp(11));

    let size = |f: &str| std::fs::metadata(out_dir.join(f)).map(|m| m.len()).unwrap_or(0);
    let files =
        ["road.obj", "markings.obj", "buildings.obj", "vegetation.obj", "poles.obj", "scene.glb", "assets.json"];
    for f in files {
        assert!(size(f) > 0, "{f} not written");
        // An OBJ's bytes count its MTL too.
        let mtl = f.strip_suffix(".obj").map_or(0, |stem| size(&format!("{stem}.mtl")));
        assert_eq!(report["bytes"][f], size(f) + mtl, "{f}");
    }
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(written["triangles"], report["triangles"]);

    // The node keeps going: another unusable message, then a new cloud (the road alone)
    // replaces the first.
    cloud_pub.publish(unlabelled).unwrap();
    cloud_pub.publish(to_pointcloud2(&road, stamp(20), XyzType::F32)).unwrap();
    let second = report_sub.recv_timeout(Duration::from_secs(300)).unwrap().expect("a second report").into_owned();
    let second: serde_json::Value = serde_json::from_str(&second.data).unwrap();
    assert_eq!(second["input"]["tiles"], 1);
    assert_eq!(second["input"]["points"], road.len());
    let bad2 = second["input"]["skipped"].as_u64().unwrap() + second["input"]["malformed"].as_u64().unwrap();
    assert_eq!(bad2, 3, "counts so far");
    assert_eq!(second["assets"]["buildings"], 0);
    let mut bsub = me.subscriber::<LabeledMesh>("/recon/mesh/buildings", Qos::transient_local(1)).unwrap();
    let b = bsub.recv_timeout(Duration::from_secs(10)).unwrap().expect("buildings").into_owned();
    assert_eq!((b.triangle_count(), b.header.clone()), (0, stamp(20)), "the new scene has no building");
    // Nothing more comes: one reconstruction per idle period.
    assert!(report_sub.recv_timeout(Duration::from_millis(1500)).unwrap().is_none(), "a third reconstruction");
    stop.stop();
    let rep = h.join().unwrap();
    assert_eq!(rep.last_exit, "ok");
    let _ = std::fs::remove_dir_all(&out_dir);
}

#[test]
fn keep_after_flush_adds_later_tiles_and_a_bad_message_starts_nothing() {
    let text = "transport: inproc\ncomposition: single_process\nnodes:\n  - node: reconstructor\n    name: recon\n    \
                params: { idle_flush_s: 0.5, keep_after_flush: true }\n";
    let kinds = [tjy_reconstructor::node::kind()];
    let l = launch::parse(&std::env::temp_dir().join("recon_keep.launch.yaml"), text, &kinds).unwrap();
    let ctx = l.context();
    let stop = Stop::new();
    let (node_ctx, node_stop, resolved, kind) = (ctx.clone(), stop.clone(), l.nodes[0].clone(), kinds[0]);
    let h = std::thread::spawn(move || launch::run_single_node(&kind, &resolved, &node_ctx, &node_stop));
    let me = ctx.node("tester").build().unwrap();
    let cloud_pub = me.publisher::<PointCloud2>("/fused/cloud_labeled", Qos::reliable(16)).unwrap();
    let mut report_sub = me.subscriber::<StringMsg>("/recon/report", Qos::transient_local(1)).unwrap();
    wait_for("the node's subscription", 30, || (cloud_pub.subscriber_count() >= 1).then_some(()));
    let header = Header { stamp: Time { sec: 1, nanosec: 0 }, frame_id: "map".into() };
    let next = |sub: &mut tjy_graph::Subscriber<StringMsg>, secs: u64| {
        let m = sub.recv_timeout(Duration::from_secs(secs)).unwrap()?.into_owned();
        Some(serde_json::from_str::<serde_json::Value>(&m.data).unwrap())
    };
    let (road, objects) = (road(), objects());
    cloud_pub.publish(to_pointcloud2(&road, header.clone(), XyzType::F64)).unwrap();
    let first = next(&mut report_sub, 300).expect("a report");
    assert_eq!((first["input"]["tiles"].as_u64(), first["assets"]["buildings"].as_u64()), (Some(1), Some(0)));
    // No x/y/z: skipped, and no new reconstruction of the same tiles.
    let no_xyz = CloudLayout::new().with("label", PointField::UINT8, 1).zeroed_cloud(header.clone(), 10);
    cloud_pub.publish(no_xyz).unwrap();
    assert!(next(&mut report_sub, 2).is_none(), "a bad message started a reconstruction");
    cloud_pub.publish(to_pointcloud2(&objects, header, XyzType::F64)).unwrap();
    let second = next(&mut report_sub, 300).expect("a second report");
    assert_eq!(second["input"]["tiles"], 2);
    assert_eq!(second["input"]["points"], road.len() + objects.len());
    assert_eq!(second["input"]["skipped"], 1);
    assert_eq!(second["assets"]["buildings"], 1);
    stop.stop();
    assert_eq!(h.join().unwrap().last_exit, "ok");
}

#[test]
fn bad_params_are_refused_at_start() {
    let kinds = [tjy_reconstructor::node::kind()];
    for (params, what) in [("idle_flush_s: 0.0", "idle_flush_s"), ("recon: { surface: { voxel_m: -1.0 } }", "voxel_m")]
    {
        let text = format!(
            "transport: inproc\ncomposition: single_process\nnodes:\n  - node: reconstructor\n    name: recon\n    \
             respawn: false\n    params: {{ {params} }}\n"
        );
        let l = launch::parse(&std::env::temp_dir().join("recon_bad.launch.yaml"), &text, &kinds).unwrap();
        let rep = launch::run_single_node(&kinds[0], &l.nodes[0], &l.context(), &Stop::new());
        assert!(rep.last_exit.contains(what), "{params}: {}", rep.last_exit);
    }
}
