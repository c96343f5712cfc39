//! Pole assets: voxel filter → Euclidean clusters → poles standing side by side split at
//! their shafts → type → a template built to the pole.
//!
//! **Side by side.** Two poles closer than the tolerance (a lamp beside a signal mast) are
//! one cluster. Within each cluster, the fine components (Euclidean at
//! `fine_tolerance_m`) that reach down to `shaft_band_m` above the cluster's foot and rise
//! at least `shaft_min_m` are shafts; shafts whose axes (median xy) are within
//! `shaft_merge_m` are one (two sides of one thick shaft). With two or more shafts the
//! cluster is split: every other fine component joins the shaft it comes nearest to. One
//! pole is never split this way: its pieces have one shaft between them.
//!
//! Per cluster: the shaft axis is the median xy of the points in the lower 40 % of its
//! height; the *reach* is the largest horizontal distance from the axis among the points
//! in the top band (`top_band_m` below the highest point), where arms, lamp heads, signal
//! heads and sign plates are. Type rules, in order:
//! - reach ≥ `signal_reach_m` → signal (a long mast arm over the road);
//! - height ≥ `lamp_min_height_m` → lamp (a tall pole; its short arm may be unseen);
//! - otherwise → sign (a short post with a plate).
//!
//! The template ([`super::library::pole_mesh`]) stands on the axis at the lowest point,
//! as tall as the cluster, its arm as long as the reach and turned toward the far top
//! points; a sign's plate is twice the reach wide.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tjy_cloud::cluster::{euclidean_clusters, EuclideanOptions};
use tjy_cloud::KdTree;

use super::library::{pole_mesh, PoleKind};
use super::{bottom_center, check_positive, check_range, clusters_of, points_of, prepare, Asset, AssetStats};
use crate::error::Result;
use crate::mesh::Mesh;

/// Parameters of [`poles`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct PoleConfig {
    /// Voxel filter leaf (m).
    pub voxel_m: f64,
    /// Euclidean cluster tolerance (m).
    pub tolerance_m: f64,
    /// Fewest input points in a pole.
    pub min_points: usize,
    /// Most voxels in a pole.
    pub max_voxels: usize,
    /// Splitting poles side by side (see the module docs; m).
    pub fine_tolerance_m: f64,
    pub shaft_band_m: f64,
    pub shaft_min_m: f64,
    pub shaft_merge_m: f64,
    /// Height of the top band searched for arms and plates (m).
    pub top_band_m: f64,
    /// Reach from which a pole is a signal (m).
    pub signal_reach_m: f64,
    /// Height from which an armless pole is a lamp (m).
    pub lamp_min_height_m: f64,
}

impl Default for PoleConfig {
    fn default() -> Self {
        Self {
            voxel_m: 0.05,
            tolerance_m: 0.5,
            min_points: 30,
            max_voxels: 250_000,
            fine_tolerance_m: 0.12,
            shaft_band_m: 1.0,
            shaft_min_m: 1.5,
            shaft_merge_m: 0.5,
            top_band_m: 1.5,
            signal_reach_m: 3.0,
            lamp_min_height_m: 4.5,
        }
    }
}

impl PoleConfig {
    /// Every parameter in range, or a [`crate::ReconError::Param`] naming the first that
    /// is not.
    pub fn validate(&self) -> Result<()> {
        check_positive("voxel_m", self.voxel_m)?;
        check_positive("tolerance_m", self.tolerance_m)?;
        if self.max_voxels == 0 {
            return Err(crate::ReconError::param("max_voxels", 0, "must be > 0"));
        }
        check_positive("fine_tolerance_m", self.fine_tolerance_m)?;
        check_range("shaft_band_m", self.shaft_band_m, 0.0, 100.0)?;
        check_range("shaft_min_m", self.shaft_min_m, 0.0, 100.0)?;
        check_range("shaft_merge_m", self.shaft_merge_m, 0.0, 100.0)?;
        check_positive("top_band_m", self.top_band_m)?;
        check_range("signal_reach_m", self.signal_reach_m, 0.0, 100.0)?;
        check_range("lamp_min_height_m", self.lamp_min_height_m, 0.0, 100.0)
    }
}

/// What one pole cluster measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoleShape {
    pub kind: PoleKind,
    /// Shaft axis (xy) and foot (lowest z).
    pub foot: [f64; 3],
    pub height_m: f64,
    pub reach_m: f64,
    /// Direction of the arm / plate (rad, from +x).
    pub yaw: f64,
}

/// Measures and types one pole from its points (see the module docs); `None` for no
/// points.
pub fn pole_shape(points: &[[f64; 3]], cfg: &PoleConfig) -> Option<PoleShape> {
    let zmin = points.iter().map(|p| p[2]).min_by(f64::total_cmp)?;
    let zmax = points.iter().map(|p| p[2]).max_by(f64::total_cmp)?;
    let h = zmax - zmin;
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let low: Vec<&[f64; 3]> = points.iter().filter(|p| p[2] <= zmin + 0.4 * h).collect();
    let axis = [median(low.iter().map(|p| p[0]).collect()), median(low.iter().map(|p| p[1]).collect())];
    let dist = |p: &[f64; 3]| (p[0] - axis[0]).hypot(p[1] - axis[1]);
    let top: Vec<&[f64; 3]> = points.iter().filter(|p| p[2] >= zmax - cfg.top_band_m).collect();
    let reach = top.iter().map(|p| dist(p)).fold(0.0, f64::max);
    // Arm direction: the mean offset of the top points beyond half the reach.
    let (mut dx, mut dy) = (0.0, 0.0);
    for p in top.iter().filter(|p| dist(p) >= 0.5 * reach) {
        dx += p[0] - axis[0];
        dy += p[1] - axis[1];
    }
    let kind = if reach >= cfg.signal_reach_m {
        PoleKind::Signal
    } else if h >= cfg.lamp_min_height_m {
        PoleKind::Lamp
    } else {
        PoleKind::Sign
    };
    Some(PoleShape { kind, foot: [axis[0], axis[1], zmin], height_m: h, reach_m: reach, yaw: dy.atan2(dx) })
}

/// Poles from traffic-pole points: their assets and template meshes (see the module docs).
///
/// # Errors
/// A parameter out of range ([`PoleConfig::validate`]); a finite point too far from the
/// origin for the voxel grid.
pub fn poles(points: &[[f64; 3]], cfg: &PoleConfig) -> Result<(Vec<Asset>, Mesh)> {
    poles_with_stats(points, cfg).map(|(a, m, _)| (a, m))
}

/// [`poles`], with what it saw and did.
pub fn poles_with_stats(points: &[[f64; 3]], cfg: &PoleConfig) -> Result<(Vec<Asset>, Mesh, AssetStats)> {
    cfg.validate()?;
    let mut stats = AssetStats::default();
    let prep = prepare(points, cfg.voxel_m, &mut stats)?;
    let all: Vec<u32> = (0..prep.voxels.len() as u32).collect();
    let coarse = clusters_of(&prep, &all, cfg.tolerance_m, cfg.min_points, cfg.max_voxels, &mut stats)?;
    let split: Vec<Vec<Vec<u32>>> = coarse
        .par_iter()
        .map(|c| {
            let pts: Vec<[f64; 3]> = c.iter().map(|&v| prep.voxels.points[v as usize]).collect();
            split_shafts(&pts, cfg).into_iter().map(|g| g.into_iter().map(|i| c[i]).collect()).collect()
        })
        .collect();
    stats.clusters_split = split.iter().filter(|s| s.len() > 1).count();
    let clusters: Vec<Vec<u32>> = split.into_iter().flatten().collect();
    let mut label = vec![u32::MAX; prep.voxels.len()];
    for (k, c) in clusters.iter().enumerate() {
        for &v in c {
            label[v as usize] = k as u32;
        }
    }
    let members = points_of(&prep, &label, clusters.len());
    let built: Vec<Option<(Asset, Mesh)>> = members
        .par_iter()
        .map(|pts| {
            let s = pole_shape(pts, cfg)?;
            let mut min = [f64::INFINITY; 3];
            let mut max = [f64::NEG_INFINITY; 3];
            for p in pts {
                for k in 0..3 {
                    min[k] = min[k].min(p[k]);
                    max[k] = max[k].max(p[k]);
                }
            }
            let mut m = pole_mesh(s.kind, s.height_m, s.reach_m, 2.0 * s.reach_m);
            m.rotate_z(s.yaw);
            m.scale_translate([1.0; 3], s.foot);
            let a = Asset {
                id: 0,
                class: 4,
                kind: s.kind.kind().into(),
                min,
                max,
                bottom_center: bottom_center(min, max),
                template: s.kind.template().into(),
            };
            Some((a, m))
        })
        .collect();
    let mut assets = Vec::new();
    let mut mesh = Mesh::default();
    for (mut a, m) in built.into_iter().flatten() {
        a.id = assets.len() as u32;
        assets.push(a);
        mesh.append(&m);
    }
    stats.assets = assets.len();
    stats.triangles = mesh.triangles.len();
    Ok((assets, mesh, stats))
}

/// Splits one cluster's voxel centroids at its shafts (see the module docs): groups of
/// indices into `pts`, one group when there are fewer than two shafts.
fn split_shafts(pts: &[[f64; 3]], cfg: &PoleConfig) -> Vec<Vec<usize>> {
    let whole = || vec![(0..pts.len()).collect::<Vec<usize>>()];
    let Some(zmin) = pts.iter().map(|p| p[2]).min_by(f64::total_cmp) else { return whole() };
    let tree = KdTree::from_f64(pts);
    let opts = EuclideanOptions { tolerance_m: cfg.fine_tolerance_m as f32, min_size: 1, max_size: usize::MAX };
    let Ok(fine) = euclidean_clusters(&tree, opts) else { return whole() };
    let comps: Vec<Vec<usize>> = fine.clusters.iter().map(|c| c.iter().map(|&i| i as usize).collect()).collect();
    // Shafts and their axes.
    let mut shafts: Vec<(usize, [f64; 2])> = Vec::new();
    for (k, c) in comps.iter().enumerate() {
        let lo = c.iter().map(|&i| pts[i][2]).fold(f64::INFINITY, f64::min);
        let hi = c.iter().map(|&i| pts[i][2]).fold(f64::NEG_INFINITY, f64::max);
        if lo <= zmin + cfg.shaft_band_m && hi - lo >= cfg.shaft_min_m {
            let low: Vec<usize> = c.iter().copied().filter(|&i| pts[i][2] <= lo + cfg.shaft_band_m).collect();
            let med = |d: usize| {
                let mut v: Vec<f64> = low.iter().map(|&i| pts[i][d]).collect();
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            shafts.push((k, [med(0), med(1)]));
        }
    }
    // Shafts closer than shaft_merge_m are one: group them (first shaft of a group leads).
    let mut group_of: Vec<usize> = (0..shafts.len()).collect();
    for a in 0..shafts.len() {
        for b in 0..a {
            let (p, q) = (shafts[a].1, shafts[b].1);
            if (p[0] - q[0]).hypot(p[1] - q[1]) < cfg.shaft_merge_m {
                group_of[a] = group_of[b];
                break;
            }
        }
    }
    let mut leaders: Vec<usize> = group_of.clone();
    leaders.sort_unstable();
    leaders.dedup();
    if leaders.len() < 2 {
        return whole();
    }
    let mut out: Vec<Vec<usize>> = vec![Vec::new(); leaders.len()];
    let mut owner: Vec<Option<usize>> = vec![None; comps.len()];
    for (s, &(k, _)) in shafts.iter().enumerate() {
        let g = leaders.binary_search(&group_of[s]).unwrap_or(0);
        owner[k] = Some(g);
    }
    // Every other component joins, nearest first (single linkage, as in Prim's
    // algorithm), the group of the component it comes nearest to, so an arm follows the
    // piece of shaft it hangs from rather than whichever shaft base is nearer.
    let trees: Vec<KdTree> =
        comps.iter().map(|c| KdTree::from_f64(&c.iter().map(|&i| pts[i]).collect::<Vec<_>>())).collect();
    let gap = |a: usize, b: usize| {
        let t = &trees[a];
        comps[b].iter().filter_map(|&i| t.nearest(t.to_local(pts[i]))).map(|n| n.dist2).fold(f32::INFINITY, f32::min)
    };
    let mut best: Vec<(f32, usize)> = vec![(f32::INFINITY, usize::MAX); comps.len()];
    let relax = |best: &mut Vec<(f32, usize)>, owner: &[Option<usize>], from: usize| {
        for k in 0..comps.len() {
            if owner[k].is_none() {
                let d = gap(from, k);
                if d < best[k].0 {
                    best[k] = (d, from);
                }
            }
        }
    };
    for k in 0..comps.len() {
        if owner[k].is_some() {
            relax(&mut best, &owner, k);
        }
    }
    while let Some(k) = (0..comps.len())
        .filter(|&k| owner[k].is_none())
        .min_by(|&a, &b| best[a].0.total_cmp(&best[b].0).then(a.cmp(&b)))
    {
        owner[k] = Some(best[k].1).and_then(|f| owner.get(f).copied().flatten()).or(Some(0));
        relax(&mut best, &owner, k);
    }
    for (k, c) in comps.iter().enumerate() {
        out[owner[k].unwrap_or(0)].extend_from_slice(c);
    }
    // Points in no fine component (none: min_size is 1) would be lost; keep order stable.
    for g in &mut out {
        g.sort_unstable();
    }
    out
}
