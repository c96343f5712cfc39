//! Inputs that cannot be registered give a named error, and inputs whose registration
//! cannot be trusted give `degenerate: true` with the reason — never a silently wrong
//! transform. Nothing is lost: every input point is in the output or counted as dropped.

#![allow(clippy::unwrap_used)]

mod common;

use tjy_cloud::Cloud;
use tjy_fuser::config::{CoarseConfig, FuseConfig};
use tjy_fuser::transform::to_row_major;
use tjy_fuser::{fuse, CloudRole, FuseError, NoClock, FUSED_FROM};

fn config() -> FuseConfig {
    FuseConfig { coarse: CoarseConfig { voxel_m: 0.5, ..CoarseConfig::default() }, ..FuseConfig::default() }
}

#[test]
fn empty_and_tiny_clouds_are_named_errors() {
    let scene = common::corner_scene(1);
    let empty = Cloud::default();
    let e = fuse(&empty, &scene, &config(), &NoClock).unwrap_err();
    assert!(matches!(e, FuseError::TooFewPoints { cloud: CloudRole::Source, points: 0, .. }), "{e}");
    let e = fuse(&scene, &empty, &config(), &NoClock).unwrap_err();
    assert!(matches!(e, FuseError::TooFewPoints { cloud: CloudRole::Target, points: 0, .. }), "{e}");
    let tiny = Cloud::from_xyz(vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    let e = fuse(&tiny, &scene, &config(), &NoClock).unwrap_err();
    assert!(matches!(e, FuseError::TooFewPoints { cloud: CloudRole::Source, points: 3, .. }), "{e}");
    println!("{e}");
}

#[test]
fn nan_points_are_dropped_and_counted() {
    let target = common::corner_scene(1);
    let mut source = common::source_of(&target, &common::truth(), 0.01, 2);
    let mut target = target;
    for i in (0..source.len()).step_by(97) {
        source.xyz[i][i % 3] = f64::NAN;
    }
    target.xyz[10] = [f64::INFINITY, 0.0, 0.0];
    let nan_source = source.xyz.iter().filter(|p| p.iter().any(|v| !v.is_finite())).count();
    let f = fuse(&source, &target, &config(), &NoClock).unwrap();
    let r = &f.report;
    println!("{:?}", r.coarse);
    assert!(!r.degenerate, "{:?}", r.reason);
    assert_eq!(r.dropped.source_non_finite, nan_source);
    assert_eq!(r.dropped.target_non_finite, 1);
    assert_eq!(r.points.output, source.len() + target.len() - nan_source - 1);
    assert_eq!(f.cloud.len(), r.points.output);
    assert!(f.cloud.xyz.iter().all(|p| p.iter().all(|v| v.is_finite())));
    // Labels and the origin column survive; the source half is in the target frame.
    let from = &f.cloud.extra(FUSED_FROM).unwrap().values;
    assert_eq!(from.iter().filter(|v| **v == 1.0).count(), source.len() - nan_source);
    assert_eq!(f.cloud.label.as_ref().unwrap().len(), f.cloud.len());
}

#[test]
fn a_single_plane_is_degenerate() {
    let mut d = common::Draw::new(9);
    let plane: Vec<[f64; 3]> = (0..20_000).map(|_| [d.uniform(-20.0, 20.0), d.uniform(-20.0, 20.0), 0.0]).collect();
    let target = Cloud::from_xyz(plane);
    let source = common::source_of(&target, &common::truth(), 0.002, 10);
    let f = fuse(&source, &target, &config(), &NoClock).unwrap();
    println!("{:?}", f.report.reason);
    assert!(f.report.degenerate);
    let reason = f.report.reason.unwrap();
    assert!(reason.contains("constrains only") || reason.contains("ambiguous"), "{reason}");
}

#[test]
fn clouds_that_do_not_overlap_are_degenerate() {
    let target = common::corner_scene(1);
    let source = common::source_of(&target, &common::truth(), 0.01, 2);
    // No coarse search, and a start 1 km away: ICP finds no pairs.
    let far = nalgebra::Isometry3::translation(1000.0, 0.0, 0.0);
    let c = FuseConfig {
        coarse: CoarseConfig { enabled: false, ..CoarseConfig::default() },
        init_target_from_source: Some(to_row_major(&far)),
        ..config()
    };
    let f = fuse(&source, &target, &c, &NoClock).unwrap();
    println!("{:?}", f.report.reason);
    assert!(f.report.degenerate);
    assert!(f.report.reason.as_deref().unwrap().contains("no overlap"));
    // Every point still comes out.
    assert_eq!(f.cloud.len(), source.len() + target.len());

    // Unrelated clouds: the scene against a random blob.
    let mut d = common::Draw::new(11);
    let blob = Cloud::from_xyz(
        (0..20_000).map(|_| [d.uniform(-5.0, 5.0), d.uniform(-5.0, 5.0), d.uniform(-5.0, 5.0)]).collect(),
    );
    let f = fuse(&blob, &target, &config(), &NoClock).unwrap();
    println!("{:?} coarse {:?} fine {:?}", f.report.reason, f.report.coarse, f.report.fine[0].fitness);
    assert!(f.report.degenerate, "{:?}", f.report);
}

#[test]
fn malformed_input_is_a_named_error() {
    let target = common::corner_scene(1);
    let mut source = target.clone();
    source.label.as_mut().unwrap().pop();
    let e = fuse(&source, &target, &config(), &NoClock).unwrap_err();
    assert!(matches!(e, FuseError::MalformedCloud { cloud: CloudRole::Source, .. }), "{e}");
    let mut c = config();
    c.init_target_from_source = Some([1.0; 16]);
    assert!(matches!(fuse(&target, &target, &c, &NoClock), Err(FuseError::InvalidTransform { .. })));
    let mut c = config();
    c.fine.voxel_m = 0.0;
    assert!(matches!(
        fuse(&target, &target, &c, &NoClock),
        Err(FuseError::InvalidParameter { name: "fine.voxel_m", .. })
    ));
}
