//! Surface normals and curvature by PCA of each point's neighbourhood, as PCL's
//! `NormalEstimation` and Open3D's `estimate_normals`.
//!
//! For each query point the neighbourhood's covariance is formed in `f64` about the
//! neighbourhood mean; the normal is the eigenvector of the smallest eigenvalue and the
//! curvature ("surface variation") is `λ0 / (λ0 + λ1 + λ2)` (0 on a plane, 1/3 for an
//! isotropic blob).
//!
//! Invariants:
//! - normals are unit length, then oriented by [`Orientation`];
//! - a point whose neighbourhood cannot define a plane (fewer than 3 neighbours, all
//!   neighbours coincident or on one line: `λ1 <= 1e-9·λ2`, or a non-finite query) gets the
//!   fallback normal `[0, 0, 1]` (then oriented) and curvature 0, and is counted in
//!   [`Normals::degenerate`]: downstream code never sees NaN;
//! - one rayon task per point, results stored by index: identical for any thread count.

use crate::kdtree::{par_map_spatial, Neighbour, Neighbourhood};
use crate::{GeomError, Grid, KdTree};
use nalgebra::{Matrix3, SymmetricEigen};

/// How to choose each normal's sign (PCA leaves it arbitrary).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Orientation {
    /// Keep the eigen solver's sign: deterministic, but not meaningful.
    None,
    /// `n_z >= 0` (Open3D's default alignment direction), for ground and road scans.
    PositiveZ,
    /// Towards a viewpoint (the scanner), in the same frame as the points: `n·(v − p) >= 0`,
    /// as PCL's `flipNormalTowardsViewpoint`.
    TowardsViewpoint([f32; 3]),
}

/// Parameters of [`estimate_normals`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalOptions {
    pub neighbours: Neighbourhood,
    pub orient: Orientation,
}

/// One normal and one curvature per query point.
#[derive(Debug, Clone, PartialEq)]
pub struct Normals {
    pub normals: Vec<[f32; 3]>,
    pub curvature: Vec<f32>,
    /// How many points got the fallback (see the module docs).
    pub degenerate: usize,
}

/// The fallback normal of a degenerate neighbourhood, before orientation.
pub const FALLBACK_NORMAL: [f32; 3] = [0.0, 0.0, 1.0];

/// Normals and curvature at each of `points` from its neighbours in `tree` (`points` are
/// usually the tree's own points, `tree.points()`, but may be any points in its frame).
///
/// # Errors
/// [`GeomError::InvalidParameter`] when `opts.neighbours` is invalid
/// ([`Neighbourhood::check`]) or the viewpoint is not finite.
pub fn estimate_normals(points: &[[f32; 3]], tree: &KdTree, opts: NormalOptions) -> Result<Normals, GeomError> {
    opts.neighbours.check()?;
    if let Orientation::TowardsViewpoint(v) = opts.orient {
        if let Some(&c) = v.iter().find(|c| !c.is_finite()) {
            return Err(GeomError::InvalidParameter { name: "viewpoint", value: f64::from(c), expected: "finite" });
        }
    }
    // k nearest: a grid over the tree's points answers them as the tree does (sorted by
    // (dist², index), ties included), faster (382 k points, k = 16: 0.52 s against 0.82 s
    // for the tree, the grid's build included; cells of ~k/2.5 points did best).
    let grid = match opts.neighbours {
        Neighbourhood::Knn(k) => Some((Grid::new(tree.points(), (k as f64 / 2.5).max(1.0)), k)),
        _ => None,
    };
    let per_point: Vec<([f32; 3], f32, bool)> = par_map_spatial(points, Vec::new, |buf, i| {
        let q = points[i];
        match &grid {
            Some((g, k)) => g.knn_into(q, *k, buf),
            None => tree.neighbourhood_into(q, opts.neighbours, buf),
        }
        let (n, c, degenerate) = match pca_normal(tree.points(), buf) {
            Some((n, c)) => (n, c, false),
            None => (FALLBACK_NORMAL, 0.0, true),
        };
        (orient(n, q, opts.orient), c, degenerate)
    });
    let mut out = Normals {
        normals: Vec::with_capacity(points.len()),
        curvature: Vec::with_capacity(points.len()),
        degenerate: 0,
    };
    for (n, c, d) in per_point {
        out.normals.push(n);
        out.curvature.push(c);
        out.degenerate += usize::from(d);
    }
    Ok(out)
}

/// `n` flipped as `orient` asks, for a normal at `p`.
pub fn orient(n: [f32; 3], p: [f32; 3], orient: Orientation) -> [f32; 3] {
    let flip = match orient {
        Orientation::None => false,
        Orientation::PositiveZ => n[2] < 0.0,
        Orientation::TowardsViewpoint(v) => n[0] * (v[0] - p[0]) + n[1] * (v[1] - p[1]) + n[2] * (v[2] - p[2]) < 0.0,
    };
    if flip {
        n.map(|c| -c)
    } else {
        n
    }
}

/// The unit normal and curvature of the neighbourhood `nb` of `points`, or `None` when it is
/// degenerate (see the module docs).
pub fn pca_normal(points: &[[f32; 3]], nb: &[Neighbour]) -> Option<([f32; 3], f32)> {
    if nb.len() < 3 {
        return None;
    }
    let inv_n = 1.0 / nb.len() as f64;
    let mut mean = [0.0f64; 3];
    for n in nb {
        let p = points[n.index as usize];
        for d in 0..3 {
            mean[d] += f64::from(p[d]);
        }
    }
    mean = mean.map(|m| m * inv_n);
    let mut c = [0.0f64; 6]; // xx xy xz yy yz zz
    for n in nb {
        let p = points[n.index as usize];
        let (x, y, z) = (f64::from(p[0]) - mean[0], f64::from(p[1]) - mean[1], f64::from(p[2]) - mean[2]);
        c[0] += x * x;
        c[1] += x * y;
        c[2] += x * z;
        c[3] += y * y;
        c[4] += y * z;
        c[5] += z * z;
    }
    let m = Matrix3::new(c[0], c[1], c[2], c[1], c[3], c[4], c[2], c[4], c[5]) * inv_n;
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let eig = SymmetricEigen::new(m);
    let mut order = [0usize, 1, 2];
    order.sort_unstable_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let [l0, l1, l2] = order.map(|i| eig.eigenvalues[i].max(0.0));
    if l2 <= 0.0 || l1 <= 1e-9 * l2 {
        return None;
    }
    let v = eig.eigenvectors.column(order[0]);
    let norm = v.norm();
    if !norm.is_normal() {
        return None;
    }
    let normal = [(v[0] / norm) as f32, (v[1] / norm) as f32, (v[2] / norm) as f32];
    Some((normal, (l0 / (l0 + l1 + l2)) as f32))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_normal_and_flat_curvature() {
        let pts: Vec<[f32; 3]> = (0..100).map(|i| [(i % 10) as f32, (i / 10) as f32, 2.0]).collect();
        let tree = KdTree::new(&pts);
        let opts = NormalOptions { neighbours: Neighbourhood::Knn(8), orient: Orientation::TowardsViewpoint([0.0; 3]) };
        let n = estimate_normals(&pts, &tree, opts).unwrap();
        assert_eq!(n.degenerate, 0);
        for (v, c) in n.normals.iter().zip(&n.curvature) {
            assert!((v[2] + 1.0).abs() < 1e-6 && c.abs() < 1e-9, "{v:?} {c}");
        }
    }

    #[test]
    fn degenerate_neighbourhoods_fall_back() {
        let line: Vec<[f32; 3]> = (0..10).map(|i| [i as f32, 0.0, 0.0]).collect();
        let tree = KdTree::new(&line);
        let opts = NormalOptions { neighbours: Neighbourhood::Knn(5), orient: Orientation::PositiveZ };
        let n = estimate_normals(&line, &tree, opts).unwrap();
        assert_eq!(n.degenerate, 10);
        assert!(n.normals.iter().all(|v| *v == FALLBACK_NORMAL) && n.curvature.iter().all(|c| *c == 0.0));
        let bad = NormalOptions { neighbours: Neighbourhood::Knn(0), orient: Orientation::None };
        assert!(estimate_normals(&line, &tree, bad).is_err());
    }
}
