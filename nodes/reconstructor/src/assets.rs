//! Object assets from a labelled cloud (paper §5): plants, poles and buildings, each an
//! entry of an asset table ([`Asset`]) plus a light mesh.
//!
//! - [`vegetation`]: class 5 (tree) points → one [`Asset`] per plant, touching crowns split,
//!   each plant replaced by the procedural low-poly template of closest dimensions
//!   ([`library`]) scaled into its box;
//! - [`poles`]: class 4 points → one asset per pole, typed lamp / sign / signal, a template
//!   built to its height and arm;
//! - [`buildings`]: class 6 points → one asset per building, its footprint (oriented
//!   rectangle or convex hull) extruded from the ground to the roof.
//!
//! Shared invariants:
//! - non-finite input points are dropped and counted ([`AssetStats::non_finite`]), never a
//!   panic; an empty (or all-NaN) input gives no assets and an empty mesh;
//! - every box ([`Asset::min`], [`Asset::max`]) is the extent of the *input* points the
//!   object was made of (not of voxel centroids), so a perfectly segmented object has
//!   exactly its observed extent;
//! - the output depends on the points only: clustering is a pure function of the points,
//!   per-cluster work runs on rayon but is collected in cluster order, ties are broken by
//!   index, so the thread count cannot change a bit of it;
//! - asset ids are `0..n` in output order within one call; [`renumber`] shifts them when
//!   tables of several calls are concatenated.

use serde::Serialize;
use tjy_cloud::voxel::{voxel_centroids, voxel_key, Voxels};
use tjy_cloud::KdTree;

use crate::error::{ReconError, Result};

pub mod buildings;
mod grid;
pub mod library;
pub mod poles;
pub mod vegetation;

pub use buildings::{buildings, buildings_with_stats, BuildingConfig};
pub use library::{closest_plant, PlantTemplate, PLANT_LIBRARY};
pub use poles::{poles, poles_with_stats, PoleConfig};
pub use vegetation::{vegetation, vegetation_with_stats, VegetationConfig};

/// One entry of the asset table (serialised with the keys
/// `id, class, type, min, max, bottom_center, template`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Asset {
    /// Position in the table of one call (see [`renumber`]).
    pub id: u32,
    /// The class label the object came from (5 tree, 4 traffic pole, 6 building).
    pub class: u8,
    /// `"tree/conifer"`, `"tree/broadleaf"`, `"tree/ornamental"`, `"shrub"`, `"pole/lamp"`,
    /// `"pole/sign"`, `"pole/signal"`, `"building"`.
    #[serde(rename = "type")]
    pub kind: String,
    /// Axis-aligned box of the object's input points (m, input frame).
    pub min: [f64; 3],
    pub max: [f64; 3],
    /// Centre of the box's bottom face: where the template stands.
    pub bottom_center: [f64; 3],
    /// The template that replaces it (`"broadleaf_m"`, `"pole_lamp"`, `"extrusion_rect"`, …).
    pub template: String,
}

impl Asset {
    /// Box size (x, y, z) in metres.
    pub fn size(&self) -> [f64; 3] {
        std::array::from_fn(|k| self.max[k] - self.min[k])
    }
}

/// Shifts the ids of `assets` to `first, first + 1, …` (for concatenated tables).
pub fn renumber(assets: &mut [Asset], first: u32) {
    for (i, a) in assets.iter_mut().enumerate() {
        a.id = first + i as u32;
    }
}

/// What one asset call saw and did (for logs and reports).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct AssetStats {
    /// Points given.
    pub input_points: usize,
    /// Points dropped for a NaN or infinite coordinate.
    pub non_finite: usize,
    /// Occupied voxels after the voxel filter.
    pub voxels: usize,
    /// Vegetation: the projection-density threshold used (voxels per xy cell; a cell is
    /// kept when its count is ≥ this).
    pub density_threshold: f64,
    /// Vegetation: voxels dropped by the density filter.
    pub density_dropped: usize,
    /// Euclidean clusters kept (within the size limits).
    pub clusters: usize,
    /// Clusters dropped for too few input points / too many voxels.
    pub clusters_too_small: usize,
    pub clusters_too_large: usize,
    /// Vegetation: clusters split into more than one plant.
    pub clusters_split: usize,
    /// Vegetation: split pieces dropped for too few input points.
    pub pieces_too_small: usize,
    /// Assets out.
    pub assets: usize,
    /// Triangles in the mesh out.
    pub triangles: usize,
}

/// A cloud after the shared first steps: finite points, their voxels, and for every
/// input point its voxel (or `u32::MAX` when it was dropped).
pub(crate) struct Prepared<'a> {
    pub raw: &'a [[f64; 3]],
    pub voxels: Voxels,
    pub voxel_of: Vec<u32>,
}

/// Checks that `v` is finite and positive.
pub(crate) fn check_positive(name: &'static str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ReconError::param(name, v, "must be finite and > 0"))
    }
}

/// Checks that `v` is finite and within `[lo, hi]`.
pub(crate) fn check_range(name: &'static str, v: f64, lo: f64, hi: f64) -> Result<()> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(ReconError::param(name, v, format!("must be within [{lo}, {hi}]")))
    }
}

/// Voxel-filters `raw` (leaf `leaf_m`) and maps every input point to its voxel.
pub(crate) fn prepare<'a>(raw: &'a [[f64; 3]], leaf_m: f64, stats: &mut AssetStats) -> Result<Prepared<'a>> {
    use rayon::prelude::*;
    stats.input_points = raw.len();
    let voxels = voxel_centroids(raw, leaf_m)?;
    stats.non_finite = voxels.skipped;
    stats.voxels = voxels.len();
    // voxel_centroids succeeded, so every finite point's key fits i64.
    let voxel_of: Vec<u32> = raw
        .par_iter()
        .map(|p| match voxel_key(*p, leaf_m) {
            Ok(Some(k)) => voxels.keys.binary_search(&k).map_or(u32::MAX, |i| i as u32),
            _ => u32::MAX,
        })
        .collect();
    Ok(Prepared { raw, voxels, voxel_of })
}

/// Euclidean clusters (as voxel index lists) of the given voxels (`members`: voxel
/// indices), keeping those with at least `min_points` input points and at most
/// `max_voxels` voxels.
pub(crate) fn clusters_of(
    prep: &Prepared<'_>,
    members: &[u32],
    tolerance_m: f64,
    min_points: usize,
    max_voxels: usize,
    stats: &mut AssetStats,
) -> Result<Vec<Vec<u32>>> {
    if members.is_empty() {
        return Ok(Vec::new());
    }
    let pts: Vec<[f64; 3]> = members.iter().map(|&v| prep.voxels.points[v as usize]).collect();
    let tree = KdTree::from_f64(&pts);
    let opts =
        tjy_cloud::cluster::EuclideanOptions { tolerance_m: tolerance_m as f32, min_size: 1, max_size: usize::MAX };
    let found = tjy_cloud::cluster::euclidean_clusters(&tree, opts)?;
    let mut out = Vec::new();
    for c in found.clusters {
        let voxels: Vec<u32> = c.iter().map(|&i| members[i as usize]).collect();
        let weight: usize = voxels.iter().map(|&v| prep.voxels.counts[v as usize] as usize).sum();
        if weight < min_points {
            stats.clusters_too_small += 1;
        } else if voxels.len() > max_voxels {
            stats.clusters_too_large += 1;
        } else {
            out.push(voxels);
        }
    }
    stats.clusters = out.len();
    Ok(out)
}

/// Per group (`label_of_voxel[v]`, `u32::MAX` for none), the box of its input points and
/// their count.
pub(crate) fn boxes_of(prep: &Prepared<'_>, label_of_voxel: &[u32], groups: usize) -> Vec<([f64; 3], [f64; 3], usize)> {
    let mut out = vec![([f64::INFINITY; 3], [f64::NEG_INFINITY; 3], 0usize); groups];
    for (p, &v) in prep.raw.iter().zip(&prep.voxel_of) {
        let Some(&g) = label_of_voxel.get(v as usize) else { continue };
        if g == u32::MAX {
            continue;
        }
        let b = &mut out[g as usize];
        for k in 0..3 {
            b.0[k] = b.0[k].min(p[k]);
            b.1[k] = b.1[k].max(p[k]);
        }
        b.2 += 1;
    }
    out
}

/// The input points of each group (as [`boxes_of`]), in input order.
pub(crate) fn points_of(prep: &Prepared<'_>, label_of_voxel: &[u32], groups: usize) -> Vec<Vec<[f64; 3]>> {
    let mut out = vec![Vec::new(); groups];
    for (p, &v) in prep.raw.iter().zip(&prep.voxel_of) {
        if let Some(&g) = label_of_voxel.get(v as usize) {
            if g != u32::MAX {
                out[g as usize].push(*p);
            }
        }
    }
    out
}

/// Centre of the bottom face of a box.
pub(crate) fn bottom_center(min: [f64; 3], max: [f64; 3]) -> [f64; 3] {
    [0.5 * (min[0] + max[0]), 0.5 * (min[1] + max[1]), min[2]]
}

/// Intersection over union of two axis-aligned boxes (0 when either is empty).
pub fn aabb_iou(a_min: [f64; 3], a_max: [f64; 3], b_min: [f64; 3], b_max: [f64; 3]) -> f64 {
    let vol = |lo: [f64; 3], hi: [f64; 3]| (0..3).map(|k| (hi[k] - lo[k]).max(0.0)).product::<f64>();
    let inter = vol(std::array::from_fn(|k| a_min[k].max(b_min[k])), std::array::from_fn(|k| a_max[k].min(b_max[k])));
    let union = vol(a_min, a_max) + vol(b_min, b_max) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}
