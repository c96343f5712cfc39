//! Seeded synthetic scenes with a known motion: coarse + fine recovers it; a near-symmetric
//! intersection is never registered as a confident 180° flip; the result does not depend
//! on the thread count.

#![allow(clippy::unwrap_used)]

mod common;

use tjy_fuser::config::CoarseConfig;
use tjy_fuser::transform::{rotation_difference_rad, translation_difference_m};
use tjy_fuser::{fuse, FuseConfig, NoClock};

/// The scenes are 40 m across: descriptors on a 0.5 m voxel, ICP on 0.1 m.
fn config(per_class: bool) -> FuseConfig {
    FuseConfig { per_class, coarse: CoarseConfig { voxel_m: 0.5, ..CoarseConfig::default() }, ..FuseConfig::default() }
}

fn errors(t: &nalgebra::Isometry3<f64>) -> (f64, f64) {
    let truth = common::truth();
    (rotation_difference_rad(t, &truth).to_degrees(), translation_difference_m(t, &truth))
}

#[test]
fn corner_scene_is_recovered_to_a_hundredth_of_a_degree_and_a_centimetre() {
    let target = common::corner_scene(1);
    let source = common::source_of(&target, &common::truth(), 0.01, 2);
    for per_class in [false, true] {
        let f = fuse(&source, &target, &config(per_class), &NoClock).unwrap();
        let r = &f.report;
        let coarse = r.coarse.transform_target_from_source.unwrap();
        println!("{:?} score {} fitness {}", r.reason, r.coarse.score, r.coarse.fitness);
        println!(
            "per_class {per_class}: coarse inliers {} of {} correspondences, runner-up {:?}",
            r.coarse.inliers, r.coarse.correspondences, r.coarse.runner_up
        );
        println!("  coarse row 0 {:?}", coarse[0]);
        for (name, t) in [
            ("all", f.target_from_source),
            ("road", f.road_target_from_source),
            ("non-road", f.non_road_target_from_source),
        ] {
            let (dr, dt) = errors(&t);
            println!("  {name}: rotation error {dr:.5} deg, translation error {:.2} mm", dt * 1e3);
            assert!(dr <= 0.01 && dt <= 0.01, "{name}: {dr} deg, {dt} m");
        }
        assert!(!r.degenerate, "{:?}", r.reason);
        for step in &r.fine {
            println!(
                "  fine {}: {} iterations, rmse {:.4} m, fitness {:.3}, unconstrained {}, skipped {:?}",
                step.class, step.iterations, step.rmse_m, step.fitness, step.unconstrained_directions, step.skipped
            );
        }
        assert_eq!(r.fine.len(), if per_class { 3 } else { 1 });
        assert!(r.fine.iter().all(|s| s.skipped.is_none()));
        assert_eq!(f.cloud.len(), source.len() + target.len());
    }
}

#[test]
fn symmetric_intersection_is_correct_or_degenerate_never_a_confident_flip() {
    let target = common::intersection_scene(3);
    let source = common::source_of(&target, &common::truth(), 0.01, 4);
    let f = fuse(&source, &target, &config(false), &NoClock).unwrap();
    let r = &f.report;
    let (dr, dt) = errors(&f.target_from_source);
    println!(
        "degenerate {} ({:?}); error {dr:.3} deg, {dt:.3} m; coarse score {:.3}, runner-up {:?}",
        r.degenerate, r.reason, r.coarse.score, r.coarse.runner_up
    );
    assert!(r.degenerate || (dr < 0.1 && dt < 0.05), "a confident wrong answer: {dr} deg, {dt} m");
    if r.degenerate {
        assert!(r.reason.as_deref().is_some_and(|s| s.contains("ambiguous")), "{:?}", r.reason);
    }
}

#[test]
fn a_prior_resolves_the_symmetric_intersection() {
    let target = common::intersection_scene(3);
    let source = common::source_of(&target, &common::truth(), 0.01, 4);
    // A GNSS-like prior: 2 m and 3° off the truth, searched within 15° and 5 m.
    let rough = nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(1.5, 1.0, 0.5),
        nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 3f64.to_radians()),
    ) * common::truth();
    let mut c = config(false);
    c.init_target_from_source = Some(tjy_fuser::transform::to_row_major(&rough));
    c.prior = Some(tjy_fuser::config::PriorConfig { max_rotation_deg: 15.0, max_translation_m: 5.0 });
    let f = fuse(&source, &target, &c, &NoClock).unwrap();
    let (dr, dt) = errors(&f.target_from_source);
    println!(
        "with prior: degenerate {} ({:?}); error {dr:.4} deg, {:.2} mm",
        f.report.degenerate,
        f.report.reason,
        dt * 1e3
    );
    assert!(!f.report.degenerate, "{:?}", f.report.reason);
    assert!(dr <= 0.01 && dt <= 0.01, "{dr} deg, {dt} m");
}

#[test]
fn same_output_on_one_thread_and_on_the_pool() {
    let target = common::corner_scene(5);
    let source = common::source_of(&target, &common::truth(), 0.01, 6);
    let c = config(true);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let one = pool.install(|| fuse(&source, &target, &c, &NoClock).unwrap());
    let many = fuse(&source, &target, &c, &NoClock).unwrap();
    assert_eq!(one.report, many.report);
    assert_eq!(one.cloud, many.cloud);
}
