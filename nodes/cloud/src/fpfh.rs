//! Fast Point Feature Histograms (Rusu et al. 2009): a 33-bin rotation-invariant
//! descriptor of the surface around each point, for RANSAC correspondences in the fuser.
//!
//! The conventions are Open3D's (`compute_fpfh_feature`), which are PCL's pair features and
//! binning:
//! - pair features of `(p1, n1)`, `(p2, n2)` with `d = p2 − p1`: the source is whichever
//!   point's normal makes the smaller angle with the line `d`; with the Darboux frame
//!   `u = n1`, `v = d × u / |d × u|`, `w = u × v`: `θ = atan2(w·n2, u·n2)`, `α = v·n2`,
//!   `φ = u·d/|d|` ([`pair_features`]);
//! - bins: 11 each, `⌊11(θ + π)/2π⌋`, `⌊11(α + 1)/2⌋`, `⌊11(φ + 1)/2⌋`, clamped to 0..=10,
//!   in that order (bins 0–10, 11–21, 22–32);
//! - SPFH of a point: each neighbour (itself excluded) adds `100 / neighbours` to one bin
//!   of each sub-histogram, so each sub-histogram sums to 100;
//! - FPFH: the neighbours' SPFH weighted by `1 / dist²` (squared distance, as both Open3D
//!   and PCL do, not the paper's `1 / dist`), neighbours at distance 0 skipped, each
//!   sub-histogram renormalised to sum to 100; then [`FpfhVariant::Open3d`] adds the
//!   point's own SPFH (sub-histograms sum to 200, the descriptor to 600), while
//!   [`FpfhVariant::Pcl`] does not (100 and 300; PCL also skips pairs whose features are
//!   undefined, where Open3D bins them as zeros).
//!
//! A point without neighbours other than itself (or with a non-finite coordinate) gets the
//! zero descriptor. Sums run in `f64` in neighbour order; one rayon task per point: the
//! result does not depend on the thread count.

use std::f64::consts::PI;

use crate::kdtree::{indexable, par_collect_spatial, par_map_spatial, Neighbour, Neighbourhood};
use crate::{GeomError, KdTree};

/// Bins per descriptor (3 features × 11).
pub const FPFH_BINS: usize = 33;
const SUB: usize = 11;

/// One descriptor per point.
pub type Fpfh = [f32; FPFH_BINS];

/// Which reference implementation's final sum to follow (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FpfhVariant {
    /// Open3D: the point's own SPFH is added; bins sum to 600.
    #[default]
    Open3d,
    /// PCL `FPFHEstimation`: neighbours only; bins sum to 300.
    Pcl,
}

/// Parameters of [`compute_fpfh`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FpfhOptions {
    /// The neighbourhood of both passes (SPFH and weighting); usually a radius about 5× the
    /// point spacing (Open3D: `Hybrid { radius, max_nn: 100 }`).
    pub neighbours: Neighbourhood,
    pub variant: FpfhVariant,
}

/// The pair features `[θ, α, φ, |d|]` of `(p1, n1)` and `(p2, n2)` (see the module docs);
/// `None` when they are undefined: coincident points, or `d` parallel to the source normal.
/// Normals are expected to be unit length.
pub fn pair_features(p1: [f64; 3], n1: [f64; 3], p2: [f64; 3], n2: [f64; 3]) -> Option<[f64; 4]> {
    let mut d = sub(p2, p1);
    let len = dot(d, d).sqrt();
    if len == 0.0 {
        return None;
    }
    let angle1 = dot(n1, d) / len;
    let angle2 = dot(n2, d) / len;
    let (u, n2, phi) = if source_is_second(angle1.abs(), angle2.abs()) {
        d = d.map(|c| -c);
        (n2, n1, -angle2)
    } else {
        (n1, n2, angle1)
    };
    let v = cross(d, u);
    let v_norm = dot(v, v).sqrt();
    if v_norm == 0.0 {
        return None;
    }
    let v = v.map(|c| c / v_norm);
    let w = cross(u, v);
    Some([dot(w, n2).atan2(dot(u, n2)), dot(v, n2), phi, len])
}

/// Open3D's source test `acos(c1) > acos(c2)` on the cosines `c1 = |n1·d̂|`, `c2 = |n2·d̂|`,
/// with the same outcome and without the two `acos` in all but near ties. `acos` falls
/// with slope at least 1 on `[0, 1]`, so cosines more than `1e-9` apart give arcs more
/// than `1e-9` apart, far beyond the library's 1-ulp error (2.2e-16 near π/2): the arcs
/// compare as the cosines do, reversed. Near ties, and a cosine rounded above 1 (whose
/// `acos` is NaN, which compares false), are decided by `acos` itself, so that two
/// cosines rounding to the same arc (both below ~1e-16, as on every coplanar pair) do not
/// swap: comparing the cosines there would swap on rounding noise.
#[inline]
fn source_is_second(c1: f64, c2: f64) -> bool {
    if c1 <= 1.0 && c2 <= 1.0 && (c1 - c2).abs() > 1e-9 {
        c1 < c2
    } else {
        c1.acos() > c2.acos()
    }
}

/// The three bin indices (0..=10 each, not yet offset by sub-histogram) of pair features.
pub fn pair_bins(f: [f64; 4]) -> [usize; 3] {
    // Written as Open3D writes them, so values on a bin edge fall the same way.
    let clamp = |x: f64| (x.floor().max(0.0) as usize).min(SUB - 1);
    [clamp(11.0 * (f[0] + PI) / (2.0 * PI)), clamp(11.0 * (f[1] + 1.0) * 0.5), clamp(11.0 * (f[2] + 1.0) * 0.5)]
}

/// FPFH descriptors of every point of `tree` (`normals[i]` is the unit normal of
/// `tree.points()[i]`).
///
/// # Errors
/// [`GeomError::LengthMismatch`] when `normals.len() != tree.len()`;
/// [`GeomError::InvalidParameter`] for an invalid neighbourhood ([`Neighbourhood::check`]).
pub fn compute_fpfh(tree: &KdTree, normals: &[[f32; 3]], opts: FpfhOptions) -> Result<Vec<Fpfh>, GeomError> {
    GeomError::check_len("normals", tree.len(), normals.len())?;
    opts.neighbours.check()?;
    let points = tree.points();
    let neighbours_of = |i: usize, buf: &mut Vec<Neighbour>| {
        buf.clear();
        if indexable(points[i]) {
            tree.neighbourhood_into(points[i], opts.neighbours, buf);
            buf.retain(|n| n.index as usize != i);
        }
    };
    // Both passes use the same neighbourhoods: searched once and kept when they are
    // bounded in size and fit the budget, else searched again in the second pass.
    let kept: Option<Vec<Vec<Neighbour>>> = match opts.neighbours {
        Neighbourhood::Knn(k) | Neighbourhood::Hybrid { max_nn: k, .. }
            if points.len().saturating_mul(k) <= KEPT_NEIGHBOURS_MAX =>
        {
            Some(par_collect_spatial(points, |i| {
                let mut buf = Vec::new();
                neighbours_of(i, &mut buf);
                buf
            }))
        }
        _ => None,
    };
    let with_neighbours = |buf: &mut Vec<Neighbour>, i: usize, f: &dyn Fn(&[Neighbour]) -> Fpfh| match &kept {
        Some(lists) => f(&lists[i]),
        None => {
            neighbours_of(i, buf);
            f(buf)
        }
    };
    let spfh: Vec<Fpfh> = par_map_spatial(points, Vec::new, |buf, i| {
        with_neighbours(buf, i, &|nb| spfh_of(points, normals, i, nb, opts.variant))
    });
    let fpfh =
        par_map_spatial(points, Vec::new, |buf, i| with_neighbours(buf, i, &|nb| fpfh_of(&spfh, i, nb, opts.variant)));
    Ok(fpfh)
}

/// Neighbours kept between the two passes at most (8 bytes each: 256 MB).
const KEPT_NEIGHBOURS_MAX: usize = 32 << 20;

/// The FPFH of point `i` from its neighbours' SPFH (see the module docs).
fn fpfh_of(spfh: &[Fpfh], i: usize, buf: &[Neighbour], variant: FpfhVariant) -> Fpfh {
    let mut out = [0.0f32; FPFH_BINS];
    if buf.is_empty() {
        return out;
    }
    let mut acc = [0.0f64; FPFH_BINS];
    let mut sum = [0.0f64; 3];
    for n in buf.iter().filter(|n| n.dist2 > 0.0) {
        let w = 1.0 / f64::from(n.dist2);
        for (b, &h) in spfh[n.index as usize].iter().enumerate() {
            let v = f64::from(h) * w;
            sum[b / SUB] += v;
            acc[b] += v;
        }
    }
    let scale = sum.map(|s| if s != 0.0 { 100.0 / s } else { 0.0 });
    let own = variant == FpfhVariant::Open3d;
    for b in 0..FPFH_BINS {
        let mut v = acc[b] * scale[b / SUB];
        if own {
            v += f64::from(spfh[i][b]);
        }
        out[b] = v as f32;
    }
    out
}

/// The SPFH of point `i` over its neighbours `nb` (itself already excluded).
fn spfh_of(points: &[[f32; 3]], normals: &[[f32; 3]], i: usize, nb: &[Neighbour], variant: FpfhVariant) -> Fpfh {
    let mut h = [0.0f64; FPFH_BINS];
    if nb.is_empty() {
        return [0.0; FPFH_BINS];
    }
    let incr = 100.0 / nb.len() as f64;
    let wide = |v: [f32; 3]| v.map(f64::from);
    let (p, n) = (wide(points[i]), wide(normals[i]));
    for nbr in nb {
        let j = nbr.index as usize;
        let f = match pair_features(p, n, wide(points[j]), wide(normals[j])) {
            Some(f) => f,
            None if variant == FpfhVariant::Open3d => [0.0; 4],
            None => continue,
        };
        let [b0, b1, b2] = pair_bins(f);
        h[b0] += incr;
        h[SUB + b1] += incr;
        h[2 * SUB + b2] += incr;
    }
    h.map(|v| v as f32)
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_features_by_hand() {
        // Two points on the x axis, both normals +z: a flat pair.
        let f = pair_features([0.0; 3], [0.0, 0.0, 1.0], [2.0, 0.0, 0.0], [0.0, 0.0, 1.0]).unwrap();
        assert_eq!(f, [0.0, 0.0, 0.0, 2.0]);
        assert_eq!(pair_bins(f), [5, 5, 5]);
        assert!(pair_features([0.0; 3], [0.0, 0.0, 1.0], [0.0; 3], [0.0, 0.0, 1.0]).is_none());
        // The line along the source normal: v is undefined.
        assert!(pair_features([0.0; 3], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]).is_none());
        // Extremes clamp into the last bin.
        assert_eq!(pair_bins([PI, 1.0, 1.0, 1.0]), [10, 10, 10]);
        assert_eq!(pair_bins([-PI, -1.0, -1.0, 1.0]), [0, 0, 0]);
    }

    #[test]
    fn source_test_agrees_with_the_arc_comparison() {
        // Every pair from a grid dense near 0 and 1, near ties, and cosines rounded above 1.
        let mut c: Vec<f64> = (0..=2000).map(|i| f64::from(i) / 2000.0).collect();
        for e in [1e-18, 1e-17, 5e-17, 1e-16, 3e-16, 1e-12, 1e-10, 1e-9, 2e-9, 1e-8] {
            c.extend([e, 1.0 - e, 0.5 + e, 0.5 - e, 1.0 + e]);
        }
        c.extend([0.0, 1.0, 1.0 + f64::EPSILON, 0.3 + 1e-9, 0.3 + 1.0000001e-9, 0.3 - 1e-9]);
        for &a in &c {
            for &b in &c {
                assert_eq!(source_is_second(a, b), a.acos() > b.acos(), "cosines {a:e} and {b:e}");
            }
        }
    }
}
