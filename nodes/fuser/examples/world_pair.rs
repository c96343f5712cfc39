//! The test world's fusion pair with any fuser config, for tuning:
//! `cargo run --release -p tjy_fuser --example world_pair -- [--dir D] [--seed S]
//! [--config C.json] [--from-truth] [--laser-truth] [--vs-laser]`. The world is generated
//! into D (default `/tmp/tjy_world_small_<seed>`) when D holds none. Prints the errors of
//! the all-class, road and non-road transforms against `truth/uav_cloud_transform.json`
//! (`--vs-laser`: against the laser's own frame, the truth composed with the drive cloud's
//! rigid georeferencing error). `--from-truth`: start at the truth, no coarse step (is the
//! optimum itself off?); `--laser-truth`: the true hit points as the laser cloud. Config:
//! a `FuseConfig` JSON (default: the node's, per-class on).

#![allow(clippy::unwrap_used)]

#[path = "../tests/world_pair/mod.rs"]
mod world_pair;

use tjy_fuser::transform::{rotation_difference_rad, to_row_major, translation_difference_m};
use tjy_fuser::{fuse, FuseConfig, WallClock};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |name: &str| args.iter().position(|a| a == name).map(|i| args[i + 1].clone());
    let seed: u64 = arg("--seed").map_or(1, |s| s.parse().unwrap());
    let dir = arg("--dir").map_or_else(|| std::env::temp_dir().join(format!("tjy_world_small_{seed}")), Into::into);
    if !dir.join("truth").exists() {
        let t = std::time::Instant::now();
        world_pair::generate("small", seed, &dir);
        eprintln!("generated {} in {:.1} s", dir.display(), t.elapsed().as_secs_f64());
    }
    let mut pair = world_pair::load(&dir);
    if args.iter().any(|a| a == "--laser-truth") {
        let rays = tjy_drive_sim::common::read_ply(&dir.join("truth/drive_rays.ply")).unwrap();
        let c = |n: &str| rays.get(n).unwrap().to_vec();
        let (x, y, z, l) = (c("x"), c("y"), c("z"), c("label"));
        let mut laser = tjy_cloud::Cloud::from_xyz((0..x.len()).map(|i| [x[i], y[i], z[i]]).collect());
        laser.label = Some(l.iter().map(|&v| v as u8).collect());
        pair.laser = laser;
    }
    {
        let b = &pair.laser_from_true;
        let (r, p, y) = b.rotation.euler_angles();
        eprintln!(
            "laser georeferencing rigid error: rotation {:.5} deg (roll {:.5} pitch {:.5} yaw {:.5}), translation {:.2} {:.2} {:.2} mm",
            b.rotation.angle().to_degrees(), r.to_degrees(), p.to_degrees(), y.to_degrees(),
            b.translation.x * 1e3, b.translation.y * 1e3, b.translation.z * 1e3
        );
    }
    let mut config: FuseConfig = arg("--config")
        .map(|p| serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap())
        .unwrap_or_else(|| serde_json::from_str::<tjy_fuser::node::FuserParams>("{}").unwrap().fuse);
    if args.iter().any(|a| a == "--from-truth") {
        config.init_target_from_source = Some(to_row_major(&pair.map_from_uavmap));
        config.coarse.enabled = false;
    }
    let f = fuse(&pair.uav, &pair.laser, &config, &WallClock::start()).unwrap();
    let truth = &if args.iter().any(|a| a == "--vs-laser") {
        pair.laser_from_true * pair.map_from_uavmap
    } else {
        pair.map_from_uavmap
    };
    for (name, t) in [
        ("all", f.target_from_source),
        ("road", f.road_target_from_source),
        ("non_road", f.non_road_target_from_source),
    ] {
        let d = t.inverse() * truth;
        println!(
            "{name:>8}: rotation error {:.5} deg, translation error {:.2} mm (residual t {:.1} {:.1} {:.1} mm, r {:.5} {:.5} {:.5} deg)",
            rotation_difference_rad(&t, truth).to_degrees(),
            translation_difference_m(&t, truth) * 1e3,
            d.translation.x * 1e3,
            d.translation.y * 1e3,
            d.translation.z * 1e3,
            d.rotation.euler_angles().0.to_degrees(),
            d.rotation.euler_angles().1.to_degrees(),
            d.rotation.euler_angles().2.to_degrees(),
        );
    }
    if let Some(c) = f.report.coarse.transform_target_from_source {
        let c = tjy_fuser::transform::from_row_major(&std::array::from_fn(|i| c[i / 4][i % 4])).unwrap();
        println!(
            "  coarse: {:.4} deg, {:.1} mm",
            rotation_difference_rad(&c, truth).to_degrees(),
            translation_difference_m(&c, truth) * 1e3
        );
    }
    for s in &f.report.fine {
        println!(
            "  fine {}: {} + {} points, {} iterations, rmse {:.4} m, fitness {:.3}, unconstrained {} {}",
            s.class,
            s.source_points,
            s.target_points,
            s.iterations,
            s.rmse_m,
            s.fitness,
            s.unconstrained_directions,
            s.skipped.as_deref().unwrap_or("")
        );
    }
    println!("  degenerate {} {:?}; timings {:?}", f.report.degenerate, f.report.reason, f.report.timings_s);
}
