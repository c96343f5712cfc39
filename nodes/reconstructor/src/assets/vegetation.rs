//! Vegetation assets (paper §5): voxel filter → projection density filter → Euclidean
//! clusters → touching crowns split into plants → a box per plant → the closest template.
//!
//! **Projection density, at any density.** The paper keeps the 10 cm xy cells holding more
//! than T = 500 points, a number tied to its own cloud's density. Here the cells count
//! voxels (after the voxel filter, as in the paper) and the threshold is relative: T =
//! `density_ratio` × the median count over occupied cells (`density_threshold` overrides it
//! with an absolute count, `Some(500.0)` being the paper's rule). A cell keeps its voxels
//! when its count is ≥ T. Doubling the sampling density doubles every column count and the
//! median alike, so the same cells survive at any density: sparse stray columns (fewer
//! than `density_ratio` of a typical column) go, crowns and trunks stay.
//!
//! **Cluster sizes.** `min_points` counts *input* points (the evidence behind a plant, the
//! same at any voxel size), `max_voxels` counts voxels, as the paper's 250 000 applies to
//! its voxel-filtered cloud.
//!
//! **Touching crowns.** Euclidean clustering at 1 m merges crowns closer than 1 m. Each
//! cluster is split like a marker-controlled watershed on its canopy height model: the
//! highest point per 10 cm cell, holes closed by a max filter (`fill_m`), smoothed by a
//! mean filter (`smooth_m`); tree tops are the local maxima within `seed_radius_m` standing
//! at least `min_tree_height_m` above the cluster's lowest point; two tops whose straight
//! line never dips more than `valley_m` below the lower one are one crown (the lower top
//! is dropped). Cells are flooded from the seeds in decreasing height, so a boundary
//! forms in the valley between crowns; points take their cell's plant.
//! Trunks seen near the ground (compact upright groups in a band above the local ground,
//! reaching down to the band's foot) are seeds too, first: a small crown leaning on a tall
//! one has no top of its own, but it has a trunk; a top is then only a new plant when the
//! canopy dips between it and every trunk.
//!
//! The canopy flood alone gives a small crown leaning on a tall one only the cells below
//! its own trunk's cell: the tall crown's flood comes down over its shoulder first. So the
//! voxels are then shared out in 3-D, in two steps:
//! - **comparative shortest paths** (Tao et al. 2015): voxels within `geodesic_radius_m`
//!   are joined, and each goes to the seed whose path (from its trunk's voxels; from a
//!   top's highest voxel, costed as if it had come up a trunk) reaches it shortest. A tree
//!   grows out from its trunk, so a small crown is reached from its own trunk long before
//!   the tall tree's path has come up its trunk and across its crown; voxels no path
//!   reaches keep the flood's answer;
//! - **Gaussian refinement** (classification EM): each piece is a 3-D Gaussian weighted by
//!   its share of the voxels, and every voxel but the trunks' moves to the piece under
//!   which it is likeliest, until nothing moves (`gaussian_iterations` at most). Paths
//!   leak where crowns interpenetrate (the lower flank of a tall crown reached from the
//!   small neighbour's trunk); a crown is one compact body, so those voxels lie deep in the
//!   tall crown's ellipsoid and far out in the small one's, and go back.
//!
//! On six rows of the test world's trees with crowns overlapping by up to 0.6 m (the
//! `assets` test, 84 trees), the flood alone matches 58 % of the trees one-to-one, paths
//! alone 80 %, both 100 %.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::grid::Raster;
use super::library::closest_plant;
use super::{bottom_center, boxes_of, check_positive, check_range, clusters_of, prepare, Asset, AssetStats};
use crate::error::Result;
use crate::mesh::Mesh;

/// Parameters of [`vegetation`]; [`Default`] gives the paper's values where it has them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct VegetationConfig {
    /// Voxel filter leaf (m).
    pub voxel_m: f64,
    /// Projection grid cell (m; paper: 0.1).
    pub cell_m: f64,
    /// Relative density threshold: fraction of the median occupied-cell count.
    pub density_ratio: f64,
    /// Absolute density threshold (voxels per cell), overriding `density_ratio`.
    pub density_threshold: Option<f64>,
    /// Euclidean cluster tolerance (m; paper: 1).
    pub tolerance_m: f64,
    /// Fewest input points in a cluster, and in a split plant (paper: 100).
    pub min_points: usize,
    /// Most voxels in a cluster (paper: 250 000).
    pub max_voxels: usize,
    /// Split clusters of touching crowns into plants.
    pub split_touching: bool,
    /// Canopy model: hole filling (max filter) and smoothing (mean filter) radii (m).
    pub fill_m: f64,
    pub smooth_m: f64,
    /// Tree tops: local maxima within this radius (m).
    pub seed_radius_m: f64,
    /// Tree tops stand at least this high above the cluster's lowest point (m).
    pub min_tree_height_m: f64,
    /// Two tops are two crowns when the canopy dips at least this much between them (m).
    pub valley_m: f64,
    /// Trunks: the height band above the local ground searched for them, and their
    /// widest xy extent (m).
    pub trunk_low_m: f64,
    pub trunk_high_m: f64,
    pub trunk_max_width_m: f64,
    /// A trunk's points reach down to within this of the band's foot (m).
    pub trunk_foot_m: f64,
    /// Split pieces by comparative shortest paths through the cluster's voxels (a voxel
    /// goes to the tree it is reached from first; edges join voxels within this distance,
    /// m); `0` keeps the canopy watershed alone.
    pub geodesic_radius_m: f64,
    /// Rounds of the Gaussian refinement of the split pieces (`0`: none).
    pub gaussian_iterations: usize,
}

impl Default for VegetationConfig {
    fn default() -> Self {
        Self {
            voxel_m: 0.05,
            cell_m: 0.1,
            density_ratio: 0.25,
            density_threshold: None,
            tolerance_m: 1.0,
            min_points: 100,
            max_voxels: 250_000,
            split_touching: true,
            fill_m: 0.3,
            smooth_m: 0.4,
            seed_radius_m: 1.0,
            min_tree_height_m: 1.5,
            valley_m: 0.5,
            trunk_low_m: 0.3,
            trunk_high_m: 1.1,
            trunk_max_width_m: 0.8,
            trunk_foot_m: 0.05,
            geodesic_radius_m: 0.6,
            gaussian_iterations: 30,
        }
    }
}

impl VegetationConfig {
    /// Every parameter in range, or a [`crate::ReconError::Param`] naming the first that
    /// is not.
    pub fn validate(&self) -> Result<()> {
        check_positive("voxel_m", self.voxel_m)?;
        check_positive("cell_m", self.cell_m)?;
        check_range("density_ratio", self.density_ratio, 0.0, 100.0)?;
        if let Some(t) = self.density_threshold {
            check_range("density_threshold", t, 0.0, 1e12)?;
        }
        check_positive("tolerance_m", self.tolerance_m)?;
        if self.max_voxels == 0 {
            return Err(crate::ReconError::param("max_voxels", 0, "must be > 0"));
        }
        check_range("fill_m", self.fill_m, 0.0, 10.0)?;
        check_range("smooth_m", self.smooth_m, 0.0, 10.0)?;
        check_positive("seed_radius_m", self.seed_radius_m)?;
        check_range("min_tree_height_m", self.min_tree_height_m, 0.0, 1000.0)?;
        check_range("valley_m", self.valley_m, 0.0, 1000.0)?;
        check_range("trunk_low_m", self.trunk_low_m, 0.0, 100.0)?;
        check_range("trunk_high_m", self.trunk_high_m, self.trunk_low_m, 100.0)?;
        check_positive("trunk_max_width_m", self.trunk_max_width_m)?;
        check_range("trunk_foot_m", self.trunk_foot_m, 0.0, 100.0)?;
        check_range("geodesic_radius_m", self.geodesic_radius_m, 0.0, 5.0)?;
        // Rasters are per cluster; a cell this small against the tolerance would make
        // them huge.
        if self.cell_m < 0.01 {
            return Err(crate::ReconError::param("cell_m", self.cell_m, "must be ≥ 0.01"));
        }
        Ok(())
    }
}

/// Plants from tree points: their assets and the template meshes (see the module docs).
///
/// # Errors
/// A parameter out of range ([`VegetationConfig::validate`]); a finite point too far from
/// the origin for the voxel grid.
pub fn vegetation(points: &[[f64; 3]], cfg: &VegetationConfig) -> Result<(Vec<Asset>, Mesh)> {
    vegetation_with_stats(points, cfg).map(|(a, m, _)| (a, m))
}

/// [`vegetation`], with what it saw and did.
pub fn vegetation_with_stats(points: &[[f64; 3]], cfg: &VegetationConfig) -> Result<(Vec<Asset>, Mesh, AssetStats)> {
    cfg.validate()?;
    let mut stats = AssetStats::default();
    let prep = prepare(points, cfg.voxel_m, &mut stats)?;
    let vox = &prep.voxels;

    // Projection density: voxels per xy cell, hashed.
    let cell_of = |p: &[f64; 3]| ((p[0] / cfg.cell_m).floor() as i64, (p[1] / cfg.cell_m).floor() as i64);
    let mut counts: HashMap<(i64, i64), u32> = HashMap::new();
    for p in &vox.points {
        *counts.entry(cell_of(p)).or_insert(0) += 1;
    }
    let threshold = cfg.density_threshold.unwrap_or_else(|| {
        let mut c: Vec<u32> = counts.values().copied().collect();
        c.sort_unstable();
        c.get(c.len() / 2).map_or(0.0, |&m| cfg.density_ratio * f64::from(m))
    });
    stats.density_threshold = threshold;
    let kept: Vec<u32> =
        (0..vox.len() as u32).filter(|&v| f64::from(counts[&cell_of(&vox.points[v as usize])]) >= threshold).collect();
    stats.density_dropped = vox.len() - kept.len();

    let clusters = clusters_of(&prep, &kept, cfg.tolerance_m, cfg.min_points, cfg.max_voxels, &mut stats)?;

    // Plants: per cluster, the split pieces (voxel lists), in cluster order.
    let pieces: Vec<Vec<Vec<u32>>> = clusters
        .par_iter()
        .map(|c| if cfg.split_touching { split_crowns(&vox.points, c, cfg) } else { vec![c.clone()] })
        .collect();
    stats.clusters_split = pieces.iter().filter(|p| p.len() > 1).count();
    let mut label = vec![u32::MAX; vox.len()];
    let mut n = 0u32;
    for piece in pieces.iter().flatten() {
        let weight: usize = piece.iter().map(|&v| vox.counts[v as usize] as usize).sum();
        if weight < cfg.min_points {
            stats.pieces_too_small += 1;
            continue;
        }
        for &v in piece {
            label[v as usize] = n;
        }
        n += 1;
    }

    let boxes = boxes_of(&prep, &label, n as usize);
    let mut assets = Vec::with_capacity(boxes.len());
    let mut mesh = Mesh::default();
    for (min, max, _) in boxes {
        let size: [f64; 3] = std::array::from_fn(|k| max[k] - min[k]);
        let t = closest_plant(size);
        mesh.append(&t.fit(min, max));
        assets.push(Asset {
            id: assets.len() as u32,
            class: 5,
            kind: t.species.kind().into(),
            min,
            max,
            bottom_center: bottom_center(min, max),
            template: t.name.into(),
        });
    }
    stats.assets = assets.len();
    stats.triangles = mesh.triangles.len();
    Ok((assets, mesh, stats))
}

/// A total order on raster values for the flood queue (values are never NaN there).
#[derive(PartialEq)]
struct Height(f64);
impl Eq for Height {}
impl PartialOrd for Height {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Height {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&o.0)
    }
}

/// Splits one cluster (voxel indices into `pts`) into plants (see the module docs).
fn split_crowns(pts: &[[f64; 3]], cluster: &[u32], cfg: &VegetationConfig) -> Vec<Vec<u32>> {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for &v in cluster {
        for k in 0..3 {
            lo[k] = lo[k].min(pts[v as usize][k]);
            hi[k] = hi[k].max(pts[v as usize][k]);
        }
    }
    let cells = |m: f64| (m / cfg.cell_m).round() as usize;
    let mut chm = Raster::covering([lo[0], lo[1]], [hi[0], hi[1]], cfg.cell_m, cells(cfg.fill_m) + 1);
    let cell_of: Vec<usize> = cluster.iter().map(|&v| chm.index(pts[v as usize])).collect();
    for (&v, &c) in cluster.iter().zip(&cell_of) {
        let z = pts[v as usize][2];
        if chm.v[c].is_nan() || z > chm.v[c] {
            chm.v[c] = z;
        }
    }
    // Close holes (empty cells take the highest value near them; occupied cells keep
    // theirs, so valleys stay as deep as they are), then smooth.
    let filled = chm.max_filter(cells(cfg.fill_m));
    let closed =
        Raster { v: chm.v.iter().zip(&filled.v).map(|(&a, &b)| if a.is_nan() { b } else { a }).collect(), ..chm };
    let h = closed.mean_filter(cells(cfg.smooth_m));
    let win = h.max_filter(cells(cfg.seed_radius_m).max(1));

    // Tree tops, highest first (ties: smaller cell index first).
    let mut tops: Vec<usize> = (0..h.v.len())
        .filter(|&c| !h.v[c].is_nan() && h.v[c] >= win.v[c] && h.v[c] - lo[2] >= cfg.min_tree_height_m)
        .collect();
    tops.sort_by(|&a, &b| h.v[b].total_cmp(&h.v[a]).then(a.cmp(&b)));
    // Trunks are tree positions whatever the crowns do (a small crown leaning on a tall
    // one has no top of its own); tops far from every trunk add the trees whose trunks
    // were not seen.
    // Each seed is a cell of `h` and the voxels a path from it starts at, with their
    // start costs (see `geodesic_owners`).
    let mut seeds: Vec<usize> = Vec::new();
    let mut sources: Vec<Vec<(u32, f64)>> = Vec::new();
    // The cluster's voxels by position in `cluster`: sources, paths and pieces index these.
    let local: Vec<[f64; 3]> = cluster.iter().map(|&v| pts[v as usize]).collect();
    for (t, members) in trunks(&local, lo, hi, cfg) {
        let c = h.index([t[0], t[1], 0.0]);
        if !h.v[c].is_nan() && !seeds.contains(&c) {
            seeds.push(c);
            let base = members.iter().map(|&i| local[i as usize][2]).fold(f64::INFINITY, f64::min);
            sources.push(members.iter().map(|&i| (i, local[i as usize][2] - base)).collect());
        }
    }
    let n_trunks = seeds.len();
    let mut order: Vec<usize> = (0..seeds.len()).collect();
    order.sort_by(|&a, &b| h.v[seeds[b]].total_cmp(&h.v[seeds[a]]).then(seeds[a].cmp(&seeds[b])));
    let (mut seeds, mut sources): (Vec<usize>, Vec<Vec<(u32, f64)>>) =
        order.into_iter().map(|k| (seeds[k], std::mem::take(&mut sources[k]))).unzip();
    'top: for &t in &tops {
        for &s in &seeds {
            if !valley_between(&h, s, t, cfg.valley_m) {
                continue 'top;
            }
        }
        seeds.push(t);
        // A top without a trunk seen: its path starts at its highest voxel, costed as if
        // it had come up a trunk from the cluster's foot.
        let q = h.center(t);
        let top = (0..local.len() as u32)
            .filter(|&i| {
                let p = local[i as usize];
                (p[0] - q[0]).hypot(p[1] - q[1]) <= 0.5 * cfg.seed_radius_m
            })
            .max_by(|&a, &b| local[a as usize][2].total_cmp(&local[b as usize][2]).then(b.cmp(&a)));
        sources.push(top.map(|i| vec![(i, local[i as usize][2] - lo[2] - cfg.trunk_low_m)]).unwrap_or_default());
    }
    if seeds.len() < 2 {
        return vec![cluster.to_vec()];
    }

    // Flood from the seeds in decreasing height.
    let mut owner = vec![u32::MAX; h.v.len()];
    let mut queue = BinaryHeap::new();
    for (k, &s) in seeds.iter().enumerate() {
        owner[s] = k as u32;
        queue.push((Height(h.v[s]), Reverse(s)));
    }
    while let Some((_, Reverse(c))) = queue.pop() {
        let o = owner[c];
        for nb in h.neighbours(c) {
            if owner[nb] == u32::MAX && !h.v[nb].is_nan() {
                owner[nb] = o;
                queue.push((Height(h.v[nb]), Reverse(nb)));
            }
        }
    }
    let geodesic = if cfg.geodesic_radius_m > 0.0 {
        geodesic_owners(&local, &sources, cfg.geodesic_radius_m)
    } else {
        vec![u32::MAX; cluster.len()]
    };
    let mut assign: Vec<u32> = cluster
        .iter()
        .zip(&cell_of)
        .zip(&geodesic)
        .map(|((&v, &c), &g)| {
            if g != u32::MAX {
                g
            } else if owner[c] != u32::MAX {
                owner[c]
            } else {
                // A cell no flood reached: the nearest seed in xy.
                let p = pts[v as usize];
                let d2 = |s: usize| {
                    let q = h.center(s);
                    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)
                };
                (0..seeds.len()).min_by(|&a, &b| d2(seeds[a]).total_cmp(&d2(seeds[b]))).unwrap_or(0) as u32
            }
        })
        .collect();
    if cfg.gaussian_iterations > 0 {
        // Trunk voxels stay with their trunk.
        let mut fixed = vec![false; cluster.len()];
        for (k, src) in sources.iter().enumerate().take(n_trunks) {
            for &(i, _) in src {
                fixed[i as usize] = true;
                assign[i as usize] = k as u32;
            }
        }
        refine_by_gaussians(&local, &mut assign, &fixed, seeds.len(), cfg.gaussian_iterations);
    }
    let mut out = vec![Vec::new(); seeds.len()];
    for (&v, &o) in cluster.iter().zip(&assign) {
        out[o as usize].push(v);
    }
    out.retain(|p| !p.is_empty());
    out
}

/// Classification EM over the cluster's voxels: each piece is a 3-D Gaussian (its mean
/// and covariance) weighted by its share of the voxels, and every voxel not `fixed` moves
/// to the piece under which it is likeliest, until nothing moves or after `iterations`
/// rounds. A crown is one compact body: the lower flank of a tall crown that a path from
/// a small neighbour's trunk reached first lies well inside the tall crown's ellipsoid and
/// far out in the small one's, so it goes back; a piece left with fewer than 4 voxels
/// takes no more.
fn refine_by_gaussians(local: &[[f64; 3]], assign: &mut [u32], fixed: &[bool], pieces: usize, iterations: usize) {
    use nalgebra::{Matrix3, Vector3};
    let n = local.len() as f64;
    let origin = Vector3::from(local[0]);
    let x: Vec<Vector3<f64>> = local.iter().map(|&p| Vector3::from(p) - origin).collect();
    for _ in 0..iterations {
        let mut count = vec![0usize; pieces];
        let mut sum = vec![Vector3::zeros(); pieces];
        for (p, &a) in x.iter().zip(assign.iter()) {
            count[a as usize] += 1;
            sum[a as usize] += p;
        }
        let mean: Vec<Vector3<f64>> = sum.iter().zip(&count).map(|(s, &c)| s / c.max(1) as f64).collect();
        let mut cov = vec![Matrix3::zeros(); pieces];
        for (p, &a) in x.iter().zip(assign.iter()) {
            let d = p - mean[a as usize];
            cov[a as usize] += d * d.transpose();
        }
        // Per piece: (inverse covariance, log weight − ½ log det), or None when too small.
        let model: Vec<Option<(Matrix3<f64>, f64)>> = (0..pieces)
            .map(|k| {
                if count[k] < 4 {
                    return None;
                }
                // Regularised by a 2.5 cm spread, so a flat or thin piece stays invertible.
                let c = cov[k] / count[k] as f64 + Matrix3::identity() * 0.025f64.powi(2);
                let det = c.determinant();
                let inv = c.try_inverse()?;
                (det > 0.0).then(|| (inv, (count[k] as f64 / n).ln() - 0.5 * det.ln()))
            })
            .collect();
        let next: Vec<u32> = x
            .par_iter()
            .zip(assign.par_iter())
            .zip(fixed.par_iter())
            .map(|((p, &a), &f)| {
                if f {
                    return a;
                }
                let mut best = (a, f64::NEG_INFINITY);
                for (k, m) in model.iter().enumerate() {
                    if let Some((inv, w)) = m {
                        let d = p - mean[k];
                        let score = w - 0.5 * (d.transpose() * inv * d)[0];
                        if score > best.1 {
                            best = (k as u32, score);
                        }
                    }
                }
                best.0
            })
            .collect();
        let moved = next.iter().zip(assign.iter()).filter(|(a, b)| a != b).count();
        assign.copy_from_slice(&next);
        if moved == 0 {
            break;
        }
    }
}

/// Comparative shortest paths (as Tao et al. 2015 segment crowns from a trunk): the
/// cluster's voxels joined when within `radius_m`, edges as long as they are; every voxel
/// goes to the seed whose path reaches it shortest, started at `sources[k]`'s voxels with
/// their costs. A small crown leaning on a tall one is reached from its own trunk before
/// the tall tree's path has come up its trunk and across its crown. Per cluster voxel
/// (`local`'s order): the seed, or `u32::MAX` where no path reaches.
fn geodesic_owners(local: &[[f64; 3]], sources: &[Vec<(u32, f64)>], radius_m: f64) -> Vec<u32> {
    let tree = tjy_cloud::KdTree::from_f64(local);
    let mut cost = vec![f64::INFINITY; local.len()];
    let mut owner = vec![u32::MAX; local.len()];
    let mut queue = BinaryHeap::new();
    for (k, src) in sources.iter().enumerate() {
        for &(i, c0) in src {
            let i = i as usize;
            if c0 < cost[i] {
                cost[i] = c0;
                owner[i] = k as u32;
                queue.push((Reverse(Height(c0)), i));
            }
        }
    }
    let mut near = Vec::new();
    let r = radius_m as f32;
    while let Some((Reverse(Height(c)), i)) = queue.pop() {
        if c > cost[i] {
            continue;
        }
        tree.radius_into(tree.to_local(local[i]), r, &mut near);
        for n in &near {
            let j = n.index as usize;
            let cj = c + f64::from(n.dist2).sqrt();
            if cj < cost[j] {
                cost[j] = cj;
                owner[j] = owner[i];
                queue.push((Reverse(Height(cj)), j));
            }
        }
    }
    owner
}

/// Trunks in one cluster's voxels `local`: compact upright groups of points in the band
/// `trunk_low_m..trunk_high_m` above the local ground (the lowest point within ±2 cells
/// of 2 m), below every crown; each as its xy position and its voxels (indices into
/// `local`). A slice through a crown's underside is wider than `trunk_max_width_m` and
/// is not a trunk.
fn trunks(local: &[[f64; 3]], lo: [f64; 3], hi: [f64; 3], cfg: &VegetationConfig) -> Vec<([f64; 2], Vec<u32>)> {
    let mut ground = Raster::covering([lo[0], lo[1]], [hi[0], hi[1]], 2.0, 0);
    for &p in local {
        let c = ground.index(p);
        if ground.v[c].is_nan() || -p[2] > ground.v[c] {
            ground.v[c] = -p[2];
        }
    }
    let ground = ground.max_filter(2);
    let band_voxels: Vec<u32> = (0..local.len() as u32)
        .filter(|&i| {
            let p = local[i as usize];
            let above = p[2] + ground.v[ground.index(p)];
            (cfg.trunk_low_m..=cfg.trunk_high_m).contains(&above)
        })
        .collect();
    let band: Vec<[f64; 3]> = band_voxels.iter().map(|&i| local[i as usize]).collect();
    if band.is_empty() {
        return Vec::new();
    }
    let flat: Vec<[f64; 3]> = band.iter().map(|p| [p[0], p[1], 0.0]).collect();
    let tree = tjy_cloud::KdTree::from_f64(&flat);
    let opts = tjy_cloud::cluster::EuclideanOptions { tolerance_m: 0.25, min_size: 5, max_size: usize::MAX };
    let Ok(groups) = tjy_cloud::cluster::euclidean_clusters(&tree, opts) else { return Vec::new() };
    let mut out: Vec<([f64; 2], Vec<u32>)> = Vec::new();
    for g in &groups.clusters {
        let mut b =
            [f64::INFINITY, f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        let (mut sx, mut sy) = (0.0, 0.0);
        for &i in g {
            let p = band[i as usize];
            for k in 0..3 {
                b[k] = b[k].min(p[k]);
                b[k + 3] = b[k + 3].max(p[k]);
            }
            sx += p[0];
            sy += p[1];
        }
        let wide = (b[3] - b[0]).max(b[4] - b[1]);
        let tall = b[5] - b[2];
        let c = [sx / g.len() as f64, sy / g.len() as f64];
        // A trunk stands on the ground: its group reaches down to the band's foot (a
        // low-hanging crown's underside, cut by the band, does not).
        let low = g
            .iter()
            .map(|&i| band[i as usize][2] + ground.v[ground.index(band[i as usize])])
            .fold(f64::INFINITY, f64::min);
        // Two sides of one trunk seen apart are one trunk.
        if wide <= cfg.trunk_max_width_m
            && tall >= 0.5 * (cfg.trunk_high_m - cfg.trunk_low_m)
            && low <= cfg.trunk_low_m + cfg.trunk_foot_m
            && out.iter().all(|(o, _)| (o[0] - c[0]).hypot(o[1] - c[1]) > cfg.trunk_max_width_m)
        {
            out.push((c, g.iter().map(|&i| band_voxels[i as usize]).collect()));
        }
    }
    out
}

/// Whether the canopy `h` dips at least `valley_m` below the lower of cells `a` and `b`
/// (or has a gap) on the straight line between them.
fn valley_between(h: &Raster, a: usize, b: usize, valley_m: f64) -> bool {
    let (pa, pb) = (h.center(a), h.center(b));
    let floor = h.v[a].min(h.v[b]) - valley_m;
    let len = ((pb[0] - pa[0]).powi(2) + (pb[1] - pa[1]).powi(2)).sqrt();
    let steps = (len / (0.5 * h.cell_m)).ceil().max(1.0) as usize;
    (0..=steps).any(|s| {
        let t = s as f64 / steps as f64;
        let p = [pa[0] + t * (pb[0] - pa[0]), pa[1] + t * (pb[1] - pa[1]), 0.0];
        let v = h.v[h.index(p)];
        v.is_nan() || v <= floor
    })
}
