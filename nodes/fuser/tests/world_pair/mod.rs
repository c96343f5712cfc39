//! The test world's fusion pair: the georeferenced drive cloud (laser, target, `map`) and
//! the photogrammetry-like UAV cloud (image, source, `uav_map`), with the true
//! `T_map_uavmap`.
//!
//! The laser cloud is what `tjy ingest --drive BAG --truth DIR` makes: the drive bag
//! georeferenced by `tjy_lidar_ingest::offline::ingest_bag` with the estimated trajectory
//! (GNSS/IMU/odometry noise, scanner noise: the errors the drive really has), in the map
//! frame of the world's own origin, each point labelled with the class of its ray's true
//! hit (as the segmenter would, perfectly).

#![allow(dead_code, clippy::unwrap_used)]

use std::collections::HashMap;
use std::path::Path;

use nalgebra::Isometry3;
use tjy_cloud::Cloud;
use tjy_drive_sim::common::read_ply;
use tjy_drive_sim::WorldConfig;
use tjy_fuser::transform::{from_row_major, rigid_from_pairs};
use tjy_lidar_ingest::geo::MapOrigin;
use tjy_lidar_ingest::offline::{ingest_bag, Topics};
use tjy_lidar_ingest::IngestConfig;

pub struct Pair {
    pub world: WorldConfig,
    /// Laser (target, map) and image (source, uav_map) clouds, labelled.
    pub laser: Cloud,
    pub uav: Cloud,
    /// `p_map = map_from_uavmap * p_uavmap`.
    pub map_from_uavmap: Isometry3<f64>,
    /// Laser points without a truth ray (label 255).
    pub unmatched: usize,
    /// The rigid transform that best maps each laser point's true hit onto the point
    /// (least squares over every matched point): the georeferencing's own rigid error, which
    /// no registration onto this laser cloud can remove.
    pub laser_from_true: Isometry3<f64>,
}

/// Generates the world of `preset` and `seed` under `dir` (which must not hold one).
pub fn generate(preset: &str, seed: u64, dir: &Path) -> WorldConfig {
    let cfg = WorldConfig::preset(preset, seed).unwrap();
    tjy_drive_sim::world::generate(&cfg, dir).unwrap();
    cfg
}

/// The pair of a generated world folder.
pub fn load(dir: &Path) -> Pair {
    let truth = dir.join("truth");
    let world: WorldConfig = serde_json::from_str(&std::fs::read_to_string(truth.join("world.json")).unwrap()).unwrap();
    let g = world.geo;
    let cfg = IngestConfig {
        map_origin: Some(MapOrigin {
            latitude_deg: g.latitude_deg,
            longitude_deg: g.longitude_deg,
            altitude_m: g.altitude_m,
        }),
        ..IngestConfig::default()
    };
    let (tiles, _stats) = ingest_bag(&dir.join("drive"), cfg, &Topics::default()).unwrap();
    let pts: Vec<_> = tiles.iter().flat_map(|t| &t.points).collect();
    assert!(!pts.is_empty(), "the drive gave no point");

    // Labels by (scanner, scan, ray), as `tjy ingest --truth` does.
    let rays = read_ply(&truth.join("drive_rays.ply")).unwrap();
    let col = |n: &str| rays.get(n).unwrap();
    let (sc, scan, ray, label) = (col("scanner"), col("scan"), col("ray"), col("label"));
    let (x, y, z) = (col("x"), col("y"), col("z"));
    let by_ray: HashMap<(u8, u32, u16), (u8, [f64; 3])> = (0..rays.len())
        .map(|i| ((sc[i] as u8, scan[i] as u32, ray[i] as u16), (label[i] as u8, [x[i], y[i], z[i]])))
        .collect();
    let mut pairs = Vec::with_capacity(pts.len());
    let rates: Vec<f64> = world.drive.scanners.iter().map(|s| s.rate_hz).collect();
    let mut unmatched = 0;
    let labels: Vec<u8> = pts
        .iter()
        .map(|g| {
            let rate = rates.get(usize::from(g.scanner)).copied().unwrap_or(f64::NAN);
            let scan = ((g.scan_ns - world.drive.start_time_ns) as f64 * 1e-9 * rate).round() as u32;
            match by_ray.get(&(g.scanner, scan, g.ray)) {
                Some(&(l, hit)) => {
                    pairs.push((hit, g.xyz));
                    l
                }
                None => {
                    unmatched += 1;
                    255
                }
            }
        })
        .collect();
    let laser_from_true = rigid_from_pairs(pairs.iter().copied()).unwrap();
    let mut laser = Cloud::from_xyz(pts.iter().map(|g| g.xyz).collect());
    laser.intensity = Some(pts.iter().map(|g| g.intensity).collect());
    laser.label = Some(labels);

    let uav = tjy_cloud::read(truth.join("uav_cloud.ply")).unwrap();
    assert!(uav.label.is_some(), "uav_cloud.ply has labels");
    let tf: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(truth.join("uav_cloud_transform.json")).unwrap()).unwrap();
    let rows: Vec<f64> = tf["t_map_uavmap"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().clone())
        .map(|v| v.as_f64().unwrap())
        .collect();
    let map_from_uavmap = from_row_major(&rows.try_into().unwrap()).unwrap();
    Pair { world, laser, uav, map_from_uavmap, unmatched, laser_from_true }
}
