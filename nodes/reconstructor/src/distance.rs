//! Mesh-to-mesh and mesh-to-surface error, as MeshLab's "distance from reference mesh":
//! points sampled on the evaluated mesh (every vertex and every face's centroid, so the
//! sample is deterministic), each one's distance to the closest point of the reference
//! mesh; summarised as mean, RMSE, 95th percentile and maximum.

use rayon::prelude::*;
use tjy_cloud::KdTree;

use crate::error::{ReconError, Result};
use crate::mesh::Mesh;

/// Summary of unsigned distances (m).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct ErrorStats {
    pub samples: usize,
    pub mean_m: f64,
    pub rmse_m: f64,
    pub p95_m: f64,
    pub max_m: f64,
}

impl ErrorStats {
    /// Summarises `d` (absolute values are taken).
    pub fn from_distances(d: &[f64]) -> Self {
        if d.is_empty() {
            return Self::default();
        }
        let mut a: Vec<f64> = d.iter().map(|x| x.abs()).collect();
        a.sort_by(f64::total_cmp);
        let n = a.len() as f64;
        let mean_m = a.iter().sum::<f64>() / n;
        let rmse_m = (a.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
        let p95_m = a[((0.95 * (n - 1.0)).round() as usize).min(a.len() - 1)];
        Self { samples: a.len(), mean_m, rmse_m, p95_m, max_m: a[a.len() - 1] }
    }
}

/// Sample points of `mesh`: its vertices, then its face centroids.
pub fn samples(mesh: &Mesh) -> Vec<[f64; 3]> {
    let mut out = mesh.vertices.clone();
    out.extend(face_centroids(mesh));
    out
}

/// The centroid of every face, in face order.
pub fn face_centroids(mesh: &Mesh) -> impl Iterator<Item = [f64; 3]> + '_ {
    mesh.triangles.iter().map(|t| {
        let [a, b, c] = mesh.tri(t);
        [(a[0] + b[0] + c[0]) / 3.0, (a[1] + b[1] + c[1]) / 3.0, (a[2] + b[2] + c[2]) / 3.0]
    })
}

/// Closest-point queries against a fixed triangle mesh.
pub struct MeshDistance<'a> {
    mesh: &'a Mesh,
    /// Triangle centroids (index = triangle).
    tree: KdTree,
    radius: f64,
}

impl std::fmt::Debug for MeshDistance<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MeshDistance").field("triangles", &self.mesh.triangles.len()).finish()
    }
}

impl<'a> MeshDistance<'a> {
    /// Indexes `mesh` (at least one triangle).
    pub fn new(mesh: &'a Mesh) -> Result<Self> {
        if mesh.triangles.is_empty() {
            return Err(ReconError::input("reference mesh", "has no triangles"));
        }
        let centroids: Vec<[f64; 3]> = face_centroids(mesh).collect();
        // The longest centroid-to-corner distance bounds how far a triangle's closest
        // point can be from its centroid.
        let radius = mesh
            .triangles
            .iter()
            .zip(&centroids)
            .map(|(t, c)| mesh.tri(t).iter().map(|v| dist(*v, *c)).fold(0.0, f64::max))
            .fold(0.0, f64::max);
        Ok(Self { mesh, tree: KdTree::from_f64(&centroids), radius })
    }

    /// Distance from `p` to the mesh: the triangle of the nearest centroid gives an upper
    /// bound `d0`; every triangle whose centroid is within `d0 + radius` is then checked
    /// exactly (`radius`: the largest centroid-to-corner distance).
    pub fn distance(&self, p: [f64; 3]) -> f64 {
        let q = self.tree.to_local(p);
        let Some(first) = self.tree.nearest(q) else { return f64::INFINITY };
        let mut best = tri_distance(p, self.mesh.tri(&self.mesh.triangles[first.index as usize]));
        // Any triangle closer than `best` has its centroid within `best + radius`.
        let cand = self.tree.radius(q, (best + self.radius) as f32 + 1e-4);
        for n in cand {
            let c = f64::from(n.dist2).sqrt();
            if c - self.radius > best {
                continue;
            }
            best = best.min(tri_distance(p, self.mesh.tri(&self.mesh.triangles[n.index as usize])));
        }
        best
    }

    /// Distances from every point (parallel, order kept).
    pub fn distances(&self, pts: &[[f64; 3]]) -> Vec<f64> {
        pts.par_iter().map(|&p| self.distance(p)).collect()
    }
}

/// MeshLab-style distance of `mesh` from `reference`.
pub fn mesh_error(mesh: &Mesh, reference: &Mesh) -> Result<ErrorStats> {
    let d = MeshDistance::new(reference)?;
    Ok(ErrorStats::from_distances(&d.distances(&samples(mesh))))
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Exact distance from `p` to triangle `t` (Ericson, Real-Time Collision Detection §5.1.5).
pub fn tri_distance(p: [f64; 3], t: [[f64; 3]; 3]) -> f64 {
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let [a, b, c] = t;
    let ab = sub(b, a);
    let ac = sub(c, a);
    let ap = sub(p, a);
    let d1 = dot(ab, ap);
    let d2 = dot(ac, ap);
    let at =
        |u: f64, v: f64| [a[0] + u * ab[0] + v * ac[0], a[1] + u * ab[1] + v * ac[1], a[2] + u * ab[2] + v * ac[2]];
    if d1 <= 0.0 && d2 <= 0.0 {
        return dist(p, a);
    }
    let bp = sub(p, b);
    let d3 = dot(ab, bp);
    let d4 = dot(ac, bp);
    if d3 >= 0.0 && d4 <= d3 {
        return dist(p, b);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return dist(p, at(v, 0.0));
    }
    let cp = sub(p, c);
    let d5 = dot(ab, cp);
    let d6 = dot(ac, cp);
    if d6 >= 0.0 && d5 <= d6 {
        return dist(p, c);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return dist(p, at(0.0, w));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        let q = [b[0] + w * (c[0] - b[0]), b[1] + w * (c[1] - b[1]), b[2] + w * (c[2] - b[2])];
        return dist(p, q);
    }
    let denom = 1.0 / (va + vb + vc);
    let v = vb * denom;
    let w = vc * denom;
    dist(p, at(v, w))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn triangle_distance_regions() {
        let t = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!((tri_distance([0.2, 0.2, 0.5], t) - 0.5).abs() < 1e-12);
        assert!((tri_distance([-1.0, 0.0, 0.0], t) - 1.0).abs() < 1e-12);
        assert!((tri_distance([0.5, -2.0, 0.0], t) - 2.0).abs() < 1e-12);
        assert!((tri_distance([1.0, 1.0, 0.0], t) - 0.5f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn matches_brute_force() {
        // A wavy grid mesh and scattered queries.
        let mut m = Mesh::default();
        let n = 30;
        for j in 0..n {
            for i in 0..n {
                let (x, y) = (i as f64 * 0.3, j as f64 * 0.2);
                m.push_vertex([x, y, (x * 1.3).sin() * 0.4 + (y * 0.7).cos() * 0.3]);
            }
        }
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let k = (j * n + i) as u32;
                m.push_quad(k, k + 1, k + 1 + n as u32, k + n as u32);
            }
        }
        let d = MeshDistance::new(&m).unwrap();
        for q in 0..300 {
            let p = [(q * 37 % 101) as f64 * 0.1 - 1.0, (q * 53 % 97) as f64 * 0.07 - 0.5, (q % 13) as f64 * 0.2 - 1.2];
            let brute = m.triangles.iter().map(|t| tri_distance(p, m.tri(t))).fold(f64::INFINITY, f64::min);
            assert!((d.distance(p) - brute).abs() < 1e-9, "query {p:?}: {} vs {brute}", d.distance(p));
        }
    }

    #[test]
    fn stats() {
        let s = ErrorStats::from_distances(&[0.0, -3.0, 4.0]);
        assert_eq!(s.samples, 3);
        assert!((s.mean_m - 7.0 / 3.0).abs() < 1e-12);
        assert!((s.rmse_m - (25.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(s.max_m, 4.0);
    }
}
