//! The simulated drive against its ground truth: georeferenced with the true trajectory,
//! every point lies on its labelled primitive within the range noise; the same seed gives
//! byte-identical bags and truth, another seed another scene.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tjy_drive_sim::common::read_ply;
use tjy_drive_sim::drive::DriveSim;
use tjy_drive_sim::geom::V3;
use tjy_drive_sim::{Scene, WorldConfig};
use tjy_msgs::{LaserScan, RosMessage, TFMessage};

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tjy_drive_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn small(seed: u64, seconds: f64) -> WorldConfig {
    let mut c = WorldConfig::preset("small", seed).expect("preset");
    c.drive.max_duration_s = seconds;
    c.reference_spacing_m = 2.0;
    c
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).expect("dir").flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(files(&p));
        } else {
            out.push(p);
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_same_bytes_other_seed_other_scene() {
    let (a, b, c) = (tmp("det_a"), tmp("det_b"), tmp("det_c"));
    tjy_drive_sim::generate(&small(7, 2.0), &a).expect("a");
    tjy_drive_sim::generate(&small(7, 2.0), &b).expect("b");
    tjy_drive_sim::generate(&small(8, 2.0), &c).expect("c");
    let (fa, fb) = (files(&a), files(&b));
    assert_eq!(fa.len(), fb.len());
    assert!(fa.len() >= 10, "{fa:?}");
    for (x, y) in fa.iter().zip(&fb) {
        assert_eq!(x.strip_prefix(&a).ok(), y.strip_prefix(&b).ok());
        assert!(std::fs::read(x).ok() == std::fs::read(y).ok(), "{} differs", x.display());
    }
    let assets = |d: &Path| std::fs::read(d.join("truth/assets.json")).expect("assets");
    assert_ne!(assets(&a), assets(&c), "another seed, another scene");
    let bag = |d: &Path| std::fs::read(d.join("drive/drive_0.mcap")).expect("bag");
    assert_ne!(bag(&a), bag(&c));
    for d in [a, b, c] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn georeferenced_points_lie_on_their_labelled_primitives() {
    let cfg = small(3, 12.0);
    let dir = tmp("georef");
    tjy_drive_sim::generate(&cfg, &dir).expect("generate");
    let scene = Scene::generate(cfg.seed, &cfg.scene).expect("scene");
    let sim = DriveSim::new(&scene, cfg.drive.clone(), cfg.geo).expect("sim");

    // The bag, read back like any consumer would.
    let scan = tjy_graph::bag::read::scan_file(&dir.join("drive/drive_0.mcap")).expect("bag");
    let mut mounts: HashMap<String, (V3, nalgebra::UnitQuaternion<f64>)> = HashMap::new();
    let mut scans: Vec<(String, LaserScan)> = Vec::new();
    for (_, m) in &scan.messages {
        if m.topic == "/tf_static" {
            for t in TFMessage::from_cdr(&m.data).expect("tf").transforms {
                let (p, q) = (t.transform.translation, t.transform.rotation);
                let rot = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
                mounts.insert(t.child_frame_id, (V3::new(p.x, p.y, p.z), rot));
            }
        } else if let Some(name) = m.topic.strip_prefix("/ips2/scan/") {
            scans.push((name.to_string(), LaserScan::from_cdr(&m.data).expect("scan")));
        }
    }
    assert_eq!(mounts.len(), cfg.drive.scanners.len() + 2, "{mounts:?}");

    // Per-ray truth, keyed by (scanner, scan, ray).
    let truth = read_ply(&dir.join("truth/drive_rays.ply")).expect("truth");
    let col = |n: &str| truth.get(n).expect(n);
    let (lab, inst, sc, sn, ry) = (col("label"), col("instance"), col("scanner"), col("scan"), col("ray"));
    let mut key: HashMap<(u8, u32, u16), usize> = HashMap::new();
    for i in 0..truth.len() {
        key.insert((sc[i] as u8, sn[i] as u32, ry[i] as u16), i);
    }

    let sigma = cfg.drive.scanners[0].range_noise_m;
    let tol = 4.0 * sigma + 1e-3;
    let t0 = cfg.drive.start_time_ns;
    let (mut checked, mut worst, mut per_class) = (0usize, 0.0f64, [0usize; 7]);
    let mut counters: HashMap<String, u32> = HashMap::new();
    for (name, s) in &scans {
        let k = cfg.drive.scanners.iter().position(|c| &c.name == name).expect("scanner") as u8;
        let (mp, mq) = mounts[&format!("ips2_scanner_{name}")];
        // Scan number within this scanner (messages are in time order).
        let period = 1.0 / cfg.drive.scanners[k as usize].rate_hz;
        let stamp = (s.header.stamp.as_nanos() - t0) as f64 / 1e9;
        let j = (stamp / period).round() as u32;
        *counters.entry(name.clone()).or_default() += 1;
        for (i, r) in s.ranges.iter().enumerate() {
            if !r.is_finite() {
                assert!(!key.contains_key(&(k, j, i as u16)), "a miss has no truth");
                continue;
            }
            let t = stamp + i as f64 * s.time_increment as f64;
            let a = s.angle_min as f64 + i as f64 * s.angle_increment as f64;
            let st = sim.traj.state(&scene, t);
            let local = V3::new(a.cos(), a.sin(), 0.0) * *r as f64;
            let p = st.position + st.rotation * (mp + mq * local);
            let idx = *key.get(&(k, j, i as u16)).unwrap_or_else(|| panic!("no truth for {name} scan {j} ray {i}"));
            let (c, ins) = (lab[idx] as u8, inst[idx] as u32);
            let d = scene.distance_to_instance(&p, c, ins, t);
            if d > tol {
                let th = V3::new(col("x")[idx], col("y")[idx], col("z")[idx]);
                let dh = scene.distance_to_instance(&th, c, ins, t);
                panic!("{name} scan {j} ray {i}: class {c} instance {ins} point {p} is {d:.4} m off its surface; true hit {th} is {:.4} from the point and {dh:.5} off the surface", (th - p).norm());
            }
            worst = worst.max(d);
            per_class[c as usize] += 1;
            checked += 1;
        }
    }
    assert_eq!(checked, truth.len(), "every truth ray was checked");
    assert!(checked > 100_000, "{checked} points");
    for (c, n) in per_class.iter().enumerate() {
        assert!(*n > 0, "class {c} never scanned: {per_class:?}");
    }
    eprintln!("{checked} points, worst {worst:.4} m (tolerance {tol:.3}), per class {per_class:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn out_of_range_options_are_named() {
    let mut c = small(1, 1.0);
    c.drive.speed_kmh = 300.0;
    assert!(c.validate().unwrap_err().contains("drive.speed_kmh = 300"));
    let mut c = small(1, 1.0);
    c.scene.lane_width_2lane_m = 3.0;
    assert!(c.validate().unwrap_err().contains("scene.lane_width_2lane_m"));
    let mut c = small(1, 1.0);
    c.drive.scanners[1].step_deg = 2.0;
    assert!(c.validate().unwrap_err().contains("scanners[1].step_deg"));
    assert!(WorldConfig::preset("huge", 1).is_err());
}

/// `laps`: the closed circuit, driven again and again with no jump (the lidar_ingest
/// filter gates a GNSS jump out as multipath), for long live runs.
#[test]
fn laps_drive_a_closed_circuit_without_jumps() {
    let one = small(1, 0.0);
    let scene = Scene::generate(one.seed, &one.scene).expect("scene");
    let mut two = one.drive.clone();
    two.max_duration_s = 0.0;
    two.laps = 2;
    let sim = DriveSim::new(&scene, two, one.geo).expect("sim");
    let d = sim.duration();
    let start = sim.traj.state(&scene, 0.0).position;
    assert!(d > 60.0, "two laps of the small world take {d} s");
    let (mut prev, dt) = (sim.traj.state(&scene, 0.0), 0.01);
    let (mut t, mut closest) = (dt, f64::INFINITY);
    while t < d {
        let s = sim.traj.state(&scene, t);
        if (0.3 * d..0.7 * d).contains(&t) {
            closest = closest.min((s.position - start).norm());
        }
        let jump = (s.position - prev.position).norm();
        assert!(jump < 25.0 * dt, "{jump} m in {dt} s at t = {t}");
        // Tight turns at walking pace reach ~3 rad/s; a heading flip would be ~300.
        assert!(s.omega.norm() < 5.0, "yaw rate {} rad/s at t = {t}", s.omega.norm());
        prev = s;
        t += dt;
    }
    // The first lap comes back to where it began: the second lap's start is smoothed into
    // the U-turn from the other lane, within a lane width or so of the first's.
    assert!(closest < 5.0, "the circuit passes {closest:.2} m from its start between laps");
}
