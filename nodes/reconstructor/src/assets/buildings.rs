//! Building assets by façade-plane extrusion, kept light: per building cluster (clusters
//! stacked in xy, a roof over its façades, are one), the xy
//! footprint extruded from the ground (lowest point) to the roof (`roof_quantile` of the
//! heights, so a chimney or a stray point does not raise the roof).
//!
//! The footprint is the convex hull of the projected voxel centroids; when the hull fills
//! at least `rect_fill` of its minimum-area oriented rectangle (a box-shaped building seen
//! with façade detail: balconies, window recesses), the rectangle is the footprint (four
//! façade planes); otherwise the hull, simplified to at most `max_vertices` corners by
//! dropping the corner that changes the area least. A building is at most
//! `4 · max_vertices − 4` triangles (walls, roof and floor).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{bottom_center, check_positive, check_range, clusters_of, points_of, prepare, Asset, AssetStats};
use crate::error::Result;
use crate::mesh::Mesh;

/// Parameters of [`buildings`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct BuildingConfig {
    /// Voxel filter leaf (m).
    pub voxel_m: f64,
    /// Euclidean cluster tolerance (m).
    pub tolerance_m: f64,
    /// Fewest input points in a building.
    pub min_points: usize,
    /// Most voxels in a building.
    pub max_voxels: usize,
    /// Clusters whose xy boxes overlap by at least this fraction of the smaller box are one
    /// building (a roof seen from above, its façades seen from the street, with a gap
    /// between them wider than the tolerance).
    pub stack_overlap: f64,
    /// The roof height: this quantile of the points' heights.
    pub roof_quantile: f64,
    /// Hull area / oriented rectangle area from which the rectangle is the footprint.
    pub rect_fill: f64,
    /// Most footprint corners (≥ 3).
    pub max_vertices: usize,
}

impl Default for BuildingConfig {
    fn default() -> Self {
        Self {
            voxel_m: 0.2,
            tolerance_m: 1.0,
            min_points: 200,
            max_voxels: 2_000_000,
            stack_overlap: 0.5,
            roof_quantile: 0.98,
            rect_fill: 0.85,
            max_vertices: 32,
        }
    }
}

impl BuildingConfig {
    /// Every parameter in range, or a [`crate::ReconError::Param`] naming the first that
    /// is not.
    pub fn validate(&self) -> Result<()> {
        check_positive("voxel_m", self.voxel_m)?;
        check_positive("tolerance_m", self.tolerance_m)?;
        if self.max_voxels == 0 {
            return Err(crate::ReconError::param("max_voxels", 0, "must be > 0"));
        }
        check_range("stack_overlap", self.stack_overlap, 0.0, 1.0)?;
        check_range("roof_quantile", self.roof_quantile, 0.0, 1.0)?;
        check_range("rect_fill", self.rect_fill, 0.0, 1.0)?;
        if self.max_vertices < 3 {
            return Err(crate::ReconError::param("max_vertices", self.max_vertices, "must be ≥ 3"));
        }
        Ok(())
    }
}

/// Buildings from building points: their assets and extruded meshes (see the module docs).
///
/// # Errors
/// A parameter out of range ([`BuildingConfig::validate`]); a finite point too far from
/// the origin for the voxel grid.
pub fn buildings(points: &[[f64; 3]], cfg: &BuildingConfig) -> Result<(Vec<Asset>, Mesh)> {
    buildings_with_stats(points, cfg).map(|(a, m, _)| (a, m))
}

/// [`buildings`], with what it saw and did.
pub fn buildings_with_stats(points: &[[f64; 3]], cfg: &BuildingConfig) -> Result<(Vec<Asset>, Mesh, AssetStats)> {
    cfg.validate()?;
    let mut stats = AssetStats::default();
    let prep = prepare(points, cfg.voxel_m, &mut stats)?;
    let all: Vec<u32> = (0..prep.voxels.len() as u32).collect();
    // Sizes are checked after merging: a few façade points under a roof seen from above
    // are too few alone but give the building its foot.
    let pieces = clusters_of(&prep, &all, cfg.tolerance_m, 1, usize::MAX, &mut stats)?;
    let mut clusters = Vec::new();
    for c in merge_stacked(&prep.voxels.points, pieces, cfg.stack_overlap) {
        let weight: usize = c.iter().map(|&v| prep.voxels.counts[v as usize] as usize).sum();
        if weight < cfg.min_points {
            stats.clusters_too_small += 1;
        } else if c.len() > cfg.max_voxels {
            stats.clusters_too_large += 1;
        } else {
            clusters.push(c);
        }
    }
    stats.clusters = clusters.len();
    let mut label = vec![u32::MAX; prep.voxels.len()];
    for (k, c) in clusters.iter().enumerate() {
        for &v in c {
            label[v as usize] = k as u32;
        }
    }
    let members = points_of(&prep, &label, clusters.len());
    let built: Vec<Option<(Asset, Mesh)>> = clusters
        .par_iter()
        .zip(&members)
        .map(|(c, pts)| {
            let xy: Vec<[f64; 2]> = c.iter().map(|&v| prep.voxels.points[v as usize]).map(|p| [p[0], p[1]]).collect();
            let (poly, rect) = footprint(&xy, cfg.rect_fill, cfg.max_vertices);
            if poly.len() < 3 {
                return None;
            }
            let mut z: Vec<f64> = pts.iter().map(|p| p[2]).collect();
            z.sort_by(f64::total_cmp);
            let ground = *z.first()?;
            let roof = z[((z.len() - 1) as f64 * cfg.roof_quantile).round() as usize];
            let mut min = [f64::INFINITY; 3];
            let mut max = [f64::NEG_INFINITY; 3];
            for p in pts {
                for k in 0..3 {
                    min[k] = min[k].min(p[k]);
                    max[k] = max[k].max(p[k]);
                }
            }
            let a = Asset {
                id: 0,
                class: 6,
                kind: "building".into(),
                min,
                max,
                bottom_center: bottom_center(min, max),
                template: if rect { "extrusion_rect" } else { "extrusion_hull" }.into(),
            };
            Some((a, extrude(&poly, ground, roof.max(ground + 0.1))))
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

/// Merges clusters (voxel index lists into `pts`) stacked over each other in xy (see
/// [`BuildingConfig::stack_overlap`]); the merged lists stay ascending, in order of their
/// first member.
fn merge_stacked(pts: &[[f64; 3]], clusters: Vec<Vec<u32>>, overlap: f64) -> Vec<Vec<u32>> {
    let boxes: Vec<[f64; 4]> = clusters
        .iter()
        .map(|c| {
            c.iter().fold([f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY], |b, &v| {
                let p = pts[v as usize];
                [b[0].min(p[0]), b[1].min(p[1]), b[2].max(p[0]), b[3].max(p[1])]
            })
        })
        .collect();
    let area = |b: &[f64; 4]| (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0);
    let mut uf = tjy_cloud::cluster::UnionFind::new(clusters.len());
    for a in 0..clusters.len() {
        for b in 0..a {
            let (x, y) = (&boxes[a], &boxes[b]);
            let inter = (x[2].min(y[2]) - x[0].max(y[0])).max(0.0) * (x[3].min(y[3]) - x[1].max(y[1])).max(0.0);
            let small = area(x).min(area(y));
            if inter > 0.0 && inter >= overlap * small {
                uf.union(a as u32, b as u32);
            }
        }
    }
    let mut groups: Vec<Vec<u32>> = vec![Vec::new(); clusters.len()];
    for (k, c) in clusters.into_iter().enumerate() {
        groups[uf.find(k as u32) as usize].extend(c);
    }
    let mut out: Vec<Vec<u32>> = groups.into_iter().filter(|g| !g.is_empty()).collect();
    for g in &mut out {
        g.sort_unstable();
    }
    out.sort_by_key(|g| g[0]);
    out
}

/// The footprint polygon (counter-clockwise) of projected points, and whether it is the
/// oriented rectangle (see the module docs). Fewer than 3 corners when the points are
/// collinear or fewer than 3.
pub fn footprint(xy: &[[f64; 2]], rect_fill: f64, max_vertices: usize) -> (Vec<[f64; 2]>, bool) {
    let hull = convex_hull(xy);
    if hull.len() < 3 {
        return (hull, false);
    }
    let rect = min_area_rect(&hull);
    let hull_area = area(&hull);
    if hull_area >= rect_fill * area(&rect) {
        return (rect, true);
    }
    let mut poly = hull;
    while poly.len() > max_vertices.max(3) {
        let n = poly.len();
        let loss = |i: usize| {
            let (a, b, c) = (poly[(i + n - 1) % n], poly[i], poly[(i + 1) % n]);
            ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])).abs()
        };
        let worst = (0..n).min_by(|&i, &j| loss(i).total_cmp(&loss(j)).then(i.cmp(&j))).unwrap_or(0);
        poly.remove(worst);
    }
    (poly, false)
}

/// Convex hull (Andrew's monotone chain), counter-clockwise, no collinear corners.
pub fn convex_hull(xy: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p: Vec<[f64; 2]> = xy.iter().copied().filter(|q| q[0].is_finite() && q[1].is_finite()).collect();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    let mut h: Vec<[f64; 2]> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = h.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> =
            if pass == 0 { Box::new(p.iter()) } else { Box::new(p.iter().rev()) };
        for &q in iter {
            while h.len() >= start + 2 && cross(h[h.len() - 2], h[h.len() - 1], q) <= 0.0 {
                h.pop();
            }
            h.push(q);
        }
        h.pop();
    }
    h
}

/// Signed area (positive counter-clockwise).
pub fn area(poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    0.5 * (0..n).map(|i| poly[i][0] * poly[(i + 1) % n][1] - poly[(i + 1) % n][0] * poly[i][1]).sum::<f64>()
}

/// The minimum-area rectangle around a convex polygon (one side along a hull edge),
/// counter-clockwise.
fn min_area_rect(hull: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let n = hull.len();
    let mut best: Option<(f64, [f64; 2], [f64; 4])> = None;
    for i in 0..n {
        let (a, b) = (hull[i], hull[(i + 1) % n]);
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        if len <= 0.0 {
            continue;
        }
        let u = [(b[0] - a[0]) / len, (b[1] - a[1]) / len];
        let (mut lo_u, mut hi_u, mut lo_v, mut hi_v) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for q in hull {
            let (su, sv) = (q[0] * u[0] + q[1] * u[1], -q[0] * u[1] + q[1] * u[0]);
            lo_u = lo_u.min(su);
            hi_u = hi_u.max(su);
            lo_v = lo_v.min(sv);
            hi_v = hi_v.max(sv);
        }
        let ar = (hi_u - lo_u) * (hi_v - lo_v);
        if best.is_none_or(|(b, _, _)| ar < b) {
            best = Some((ar, u, [lo_u, hi_u, lo_v, hi_v]));
        }
    }
    let Some((_, u, [lo_u, hi_u, lo_v, hi_v])) = best else { return hull.to_vec() };
    let at = |su: f64, sv: f64| [su * u[0] - sv * u[1], su * u[1] + sv * u[0]];
    vec![at(lo_u, lo_v), at(hi_u, lo_v), at(hi_u, hi_v), at(lo_u, hi_v)]
}

/// A closed prism over a counter-clockwise polygon from `z0` to `z1` (fan roof and floor:
/// the footprints are convex).
fn extrude(poly: &[[f64; 2]], z0: f64, z1: f64) -> Mesh {
    let mut m = Mesh::default();
    let n = poly.len();
    let b: Vec<u32> = poly.iter().map(|p| m.push_vertex([p[0], p[1], z0])).collect();
    let t: Vec<u32> = poly.iter().map(|p| m.push_vertex([p[0], p[1], z1])).collect();
    for k in 0..n {
        let j = (k + 1) % n;
        m.push_quad(b[k], b[j], t[j], t[k]);
    }
    for k in 1..n - 1 {
        m.triangles.push([t[0], t[k], t[k + 1]]);
        m.triangles.push([b[0], b[k + 1], b[k]]);
    }
    m
}
