//! The shipped demo drive (`bags/demo_drive`, default noise) georeferenced by lidar_ingest
//! and labelled from the test world's per-ray truth, shared by the reconstructor tests.

#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use tjy_drive_sim::common::read_ply;
use tjy_drive_sim::WorldConfig;
use tjy_lidar_ingest::geo::MapOrigin;
use tjy_lidar_ingest::offline::{self, Topics};
use tjy_lidar_ingest::{GeoPoint, IngestConfig};

pub struct DemoDrive {
    pub truth_dir: PathBuf,
    pub world: WorldConfig,
    /// Georeferenced with the estimated trajectory, and each point's true class.
    pub estimated: Vec<(GeoPoint, u8)>,
    /// The same rays georeferenced with the true trajectory (scanner noise only).
    pub true_track: Vec<(GeoPoint, u8)>,
}

pub fn demo_drive() -> DemoDrive {
    let repo = tjy_graph::testing::workspace_root();
    let bag = repo.join("bags/demo_drive");
    let truth_dir = repo.join("bags/demo_truth");
    let world: WorldConfig =
        serde_json::from_str(&std::fs::read_to_string(truth_dir.join("world.json")).expect("world.json"))
            .expect("parses");
    let g = world.geo;
    let cfg = IngestConfig {
        map_origin: Some(MapOrigin {
            latitude_deg: g.latitude_deg,
            longitude_deg: g.longitude_deg,
            altitude_m: g.altitude_m,
        }),
        ..IngestConfig::default()
    };
    let ply = read_ply(&truth_dir.join("drive_rays.ply")).expect("drive_rays.ply");
    let col = |n: &str| ply.get(n).unwrap_or_else(|| panic!("truth column {n}"));
    let (sc, scan, ray, label) = (col("scanner"), col("scan"), col("ray"), col("label"));
    let labels: HashMap<(u8, u32, u16), u8> =
        (0..ply.len()).map(|i| ((sc[i] as u8, scan[i] as u32, ray[i] as u16), label[i] as u8)).collect();
    let (inputs, bad) = offline::read_drive(&bag, &Topics::default()).expect("bag");
    assert!(bad.is_empty(), "{bad:?}");
    let mut est = Vec::new();
    offline::run(&inputs, cfg.clone(), |tile| est.extend(tile.points)).expect("run");
    let track = offline::read_pose_track(&bag, "/ips2/truth/odom").expect("truth track");
    let tru = offline::georeference_with_track(&inputs, &cfg, &track).expect("georeference");
    let (t0, rate) = (world.drive.start_time_ns, world.drive.scanners[0].rate_hz);
    let label_of = |p: &GeoPoint| {
        let s = ((p.scan_ns - t0) as f64 * 1e-9 * rate).round() as u32;
        labels.get(&(p.scanner, s, p.ray)).copied().unwrap_or(255)
    };
    let estimated = est.into_iter().map(|p| (p, label_of(&p))).collect();
    let true_track = tru.into_iter().map(|p| (p, label_of(&p))).collect();
    DemoDrive { truth_dir, world, estimated, true_track }
}

/// The points of the given classes.
pub fn of_class(pts: &[(GeoPoint, u8)], classes: &[u8]) -> Vec<[f64; 3]> {
    pts.iter().filter(|(_, l)| classes.contains(l)).map(|(p, _)| p.xyz).collect()
}

/// On the carriageway at least 30 cm from its edge: where the analytic height function is
/// the surface (the curbs, 15 cm boxes at the edge, are labelled road too but are not part
/// of the function).
pub fn carriageway(scene: &tjy_drive_sim::Scene, p: &[f64; 3]) -> bool {
    scene.road_at(tjy_drive_sim::geom::V2::new(p[0], p[1]), -0.3).is_some()
}
