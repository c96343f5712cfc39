//! The test world's UAV cloud (`truth/uav_cloud.ply`, frame `uav_map`, default noise:
//! 4 cm along the normal, holes, glass and feet missing) registered onto its drive — the
//! fuser's defaults as the node runs them (per-class steps on) — and compared with
//! `truth/uav_cloud_transform.json` (`p_map = T · p_uavmap`).
//!
//! Two laser clouds:
//! - **the georeferenced drive** (`tjy ingest --drive --truth`: estimated trajectory,
//!   scanner noise), the real case. That cloud is itself off the true map by a rigid
//!   0.07° of roll and millimetres (the least-squares rigid map of each point's true hit
//!   onto it; GNSS/INS error), and a registration onto it inherits that: measured against
//!   the truth it is ~0.06° / 9 mm off, against the laser's own frame (the truth composed
//!   with that rigid error) within 0.01° / 1 cm. The 0.01° asked for against the truth is
//!   therefore out of the fuser's reach with this drive; the bound asserted is the laser's
//!   own error plus 0.01°;
//! - **the true hit points** of the same rays (`truth/drive_rays.ply`): what is left is
//!   the fuser's own error, asserted within 0.01° and 1 cm of the truth.
//!
//! Translation errors are of the transform (at the map origin, the scene's centre).
//! Figures are printed (`--nocapture`) for BENCHMARKS.md.

#![allow(clippy::unwrap_used)]

mod world_pair;

use nalgebra::Isometry3;
use tjy_cloud::Cloud;
use tjy_fuser::node::FuserParams;
use tjy_fuser::transform::{rotation_difference_rad, translation_difference_m};
use tjy_fuser::{fuse, Fused, NoClock};

/// (rotation error in degrees, translation error in metres) of `t` against `truth`.
fn errors(t: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
    (rotation_difference_rad(t, truth).to_degrees(), translation_difference_m(t, truth))
}

fn print(case: &str, f: &Fused, truth: &Isometry3<f64>, against: &str, steps: bool) {
    for (name, t) in [
        ("all", f.target_from_source),
        ("road", f.road_target_from_source),
        ("non-road", f.non_road_target_from_source),
    ] {
        let (dr, dt) = errors(&t, truth);
        println!("{case}, {name} vs {against}: rotation error {dr:.5} deg, translation error {:.2} mm", dt * 1e3);
    }
    for s in f.report.fine.iter().filter(|_| steps) {
        println!(
            "  fine {}: {} + {} points, {} iterations, rmse {:.4} m, fitness {:.3}{}",
            s.class,
            s.source_points,
            s.target_points,
            s.iterations,
            s.rmse_m,
            s.fitness,
            s.skipped.as_deref().map(|w| format!(", skipped: {w}")).unwrap_or_default()
        );
    }
}

/// The true hit points of every drive ray, labelled.
fn true_hits(dir: &std::path::Path) -> Cloud {
    let rays = tjy_drive_sim::common::read_ply(&dir.join("truth/drive_rays.ply")).unwrap();
    let col = |n: &str| rays.get(n).unwrap();
    let (x, y, z, l) = (col("x"), col("y"), col("z"), col("label"));
    let mut c = Cloud::from_xyz((0..rays.len()).map(|i| [x[i], y[i], z[i]]).collect());
    c.label = Some(l.iter().map(|&v| v as u8).collect());
    c
}

#[test]
fn uav_cloud_registers_onto_the_drive_within_the_drives_own_error() {
    let dir = std::env::temp_dir().join(format!("tjy_fuser_test_world_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    world_pair::generate("small", 1, &dir);
    let pair = world_pair::load(&dir);
    let config = serde_json::from_str::<FuserParams>("{}").unwrap().fuse;
    let truth = pair.map_from_uavmap;
    let laser_frame = pair.laser_from_true * truth;
    let bias_deg = pair.laser_from_true.rotation.angle().to_degrees();
    let bias_m = pair.laser_from_true.translation.vector.norm();
    println!(
        "small world, seed 1: laser {} points ({} without a truth ray), UAV {} points; the laser's own rigid error \
         {bias_deg:.5} deg, {:.2} mm",
        pair.laser.len(),
        pair.unmatched,
        pair.uav.len(),
        bias_m * 1e3
    );

    // 1. Onto the georeferenced drive.
    let f = fuse(&pair.uav, &pair.laser, &config, &NoClock).unwrap();
    assert!(!f.report.degenerate, "{:?}", f.report.reason);
    print("georeferenced drive", &f, &truth, "truth", true);
    print("georeferenced drive", &f, &laser_frame, "laser frame", false);
    let (dr, dt) = errors(&f.target_from_source, &laser_frame);
    assert!(dr <= 0.01, "all-class rotation {dr} deg from the laser's frame");
    assert!(dt <= 0.01, "all-class translation {dt} m from the laser's frame");
    let (dr, dt) = errors(&f.target_from_source, &truth);
    assert!(dr <= bias_deg + 0.01, "all-class rotation {dr} deg from the truth (laser's own error {bias_deg} deg)");
    assert!(dt <= 0.01, "all-class translation {dt} m from the truth");
    // The per-class transforms hold the all-class yaw and shift (road) or tilt and height
    // (façades) and move the rest onto their class; the road's roll lands ~0.02° from the
    // laser's rigid frame (the laser's error is not quite rigid, and the road is where the
    // vehicle was).
    for t in [f.road_target_from_source, f.non_road_target_from_source] {
        let (dr, dt) = errors(&t, &laser_frame);
        assert!(dr <= 0.03 && dt <= 0.01, "per-class {dr} deg, {dt} m from the laser's frame");
        let (dr, dt) = errors(&t, &truth);
        assert!(dr <= bias_deg + 0.03 && dt <= 0.015, "per-class {dr} deg, {dt} m from the truth");
    }
    assert_eq!(f.cloud.len(), pair.laser.len() + pair.uav.len());

    // 2. Onto the true hit points: the fuser's own error.
    let exact = true_hits(&dir);
    let f = fuse(&pair.uav, &exact, &config, &NoClock).unwrap();
    assert!(!f.report.degenerate, "{:?}", f.report.reason);
    print("true hit points", &f, &truth, "truth", true);
    for t in [f.target_from_source, f.road_target_from_source, f.non_road_target_from_source] {
        let (dr, dt) = errors(&t, &truth);
        assert!(dr <= 0.01, "rotation {dr} deg from the truth");
        assert!(dt <= 0.01, "translation {dt} m from the truth");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
