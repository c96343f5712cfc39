//! Fine registration: ICP in three variants sharing one Gauss–Newton solver on SE(3).
//!
//! Each iteration pairs every source point `p' = T p` with its nearest target point `q`
//! (exact, [`KdTree`]), keeps pairs closer than `max_correspondence_m`, and minimises
//! `Σ dᵀ M d` with `d = q − p'` over a small left update `x ↦ exp(ω)(x − c) + c + v` about
//! the pivot `c` (the source centroid under the current transform). The variants differ only in
//! the 3×3 weight `M` of a pair:
//!
//! - [`Method::PointToPoint`]: `M = I` (Besl & McKay);
//! - [`Method::PointToPlane`]: `M = n nᵀ` with the target normal `n` (Chen & Medioni, the
//!   linearised small-angle form);
//! - [`Method::Gicp`]: `M = (C_q + R C_p Rᵀ)⁻¹` with plane-like covariances
//!   `C = I − (1 − ε) n nᵀ`, `ε = 1e-3`, i.e. eigenvalues `(ε, 1, 1)` along the local plane
//!   of the `k` nearest neighbours (Segal et al. 2009; small_gicp's "plane" regularisation).
//!
//! A pair whose target (or, for GICP, source) neighbourhood is not a plane uses `M = I`.
//! The linearisation gives `d(ξ) ≈ d + [p' − c]ₓ ω − v`, so the 6×6 normal equations are
//! `(Σ Jᵀ M J) ξ = −Σ Jᵀ M d` with `J = [[p' − c]ₓ, −I]`.
//!
//! **Unconstrained directions.** A road is a plane: it fixes height, roll and pitch and
//! nothing else. Every variant therefore also forms the point-to-plane information
//! `A = Σ j jᵀ`, `j = [(p' − c) × n, n]` with rotations scaled by the source's RMS radius
//! (so metres and radians compare), and solves the normal equations only in the span of
//! `A`'s eigenvectors with eigenvalue at least `degenerate_ratio · λ_max`. Directions the
//! geometry does not constrain keep their initial value instead of drifting with noise;
//! their number is reported as [`IcpResult::unconstrained`].
//!
//! **Held directions.** [`IcpOptions::free`] can also hold directions by choice: the
//! per-class steps estimate only what their class fixes (a road: roll, pitch and height;
//! façades: yaw and the horizontal shift), so the rest keeps the start value exactly
//! instead of being fitted to weak, biased information (a road's crown for yaw).
//!
//! **Stopping.** After `max_iterations` updates, or when an update moves less than
//! `rotation_eps_rad` and `translation_eps_m`, or when fewer than 6 pairs are left, or when
//! the transform comes back to within those bounds of one of the last [`CYCLE_WINDOW`]
//! transforms: the pairs are discrete, so ICP can cycle through a few pair sets for ever
//! (seen on the 3DMatch pair with 10-neighbour planes: the RMSE repeating to 0.01 mm for
//! 64 iterations); the loop has then converged as far as it can. [`icp_until`] also stops
//! after an update that its caller's test accepts (the coarse verification: a candidate that
//! has reached the basin of one verified before it).
//!
//! **Report.** `curve_m[k]` is the RMSE (Euclidean pair distance) of the pairs under the
//! transform after `k` updates, so it has `iterations + 1` entries and its last entry is
//! `rmse_m`; `fitness` is the fraction of finite source points with a pair.
//!
//! **Determinism.** Pair search and accumulation run on rayon over fixed chunks of
//! [`CHUNK`] source points; the chunk sums are added in chunk order, so the result is the
//! same for any thread count. Non-finite points are ignored.

use std::fmt;
use std::str::FromStr;

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Matrix6, Point3, SymmetricEigen, Translation3, Vector3, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tjy_cloud::kdtree::spatial_order_f64;
use tjy_cloud::KdTree;

use crate::surface::local_normals;
use crate::{CloudRole, FuseError};

/// Source points per accumulation chunk (fixed, so sums do not depend on threads).
pub const CHUNK: usize = 1024;

/// Transforms remembered for the cycle test (see the module docs on stopping).
pub const CYCLE_WINDOW: usize = 8;

/// GICP's covariance along the local normal, relative to 1 in the plane.
pub const GICP_EPSILON: f64 = 1e-3;

/// Fewest pairs for an update (six unknowns).
const MIN_PAIRS: usize = 6;

/// A source point without a partner in the last pass (no point of the target: the search
/// is bounded by the correspondence distance alone).
const NO_PARTNER: u32 = u32::MAX;

/// The ICP variant (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    PointToPoint,
    PointToPlane,
    #[default]
    Gicp,
}

impl Method {
    /// The name used in configs, reports and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Method::PointToPoint => "point_to_point",
            Method::PointToPlane => "point_to_plane",
            Method::Gicp => "gicp",
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Method {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "point_to_point" => Ok(Method::PointToPoint),
            "point_to_plane" => Ok(Method::PointToPlane),
            "gicp" => Ok(Method::Gicp),
            _ => Err(format!("unknown method '{s}' (gicp, point_to_plane, point_to_point)")),
        }
    }
}

/// Parameters of [`icp`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct IcpOptions {
    pub method: Method,
    /// Pairs farther apart than this are not used (m).
    pub max_correspondence_m: f64,
    pub max_iterations: usize,
    /// Convergence: an update smaller than both of these stops the loop.
    pub translation_eps_m: f64,
    pub rotation_eps_rad: f64,
    /// Neighbours (the point itself included) of the local planes. Default 10, as
    /// small_gicp's covariances: on the real small_gicp pair 20 left GICP 0.41° from the
    /// reference and 10 0.06° (`scripts/bench_fuser_peers.py`), on the test world both
    /// give the same error, and 10 costs half the neighbour search.
    pub neighbours: usize,
    /// Directions whose point-to-plane information is below this fraction of the largest
    /// are held (see the module docs).
    pub degenerate_ratio: f64,
    /// Scale `κ` (m) of a Geman–McClure weight `(κ² / (κ² + |d|²))²` on each pair
    /// (iteratively reweighted); 0 disables it (every pair weighs 1).
    pub robust_kernel_m: f64,
    /// Which of the six unknowns the solver may move: rotations about the pivot's x, y, z
    /// and translations along x, y, z; the others are held (see the module docs).
    pub free: Directions,
}

/// Unknowns an ICP may move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Directions {
    /// All six.
    #[default]
    All,
    /// Roll, pitch and height (what a road plane fixes).
    Vertical,
    /// Yaw and the horizontal shift (what vertical façades fix).
    Horizontal,
}

impl Directions {
    /// Free flags of `(ωx, ωy, ωz, vx, vy, vz)`.
    pub fn mask(self) -> [bool; 6] {
        match self {
            Directions::All => [true; 6],
            Directions::Vertical => [true, true, false, false, false, true],
            Directions::Horizontal => [false, false, true, true, true, false],
        }
    }
}

impl Default for IcpOptions {
    fn default() -> Self {
        IcpOptions {
            method: Method::Gicp,
            max_correspondence_m: 1.0,
            max_iterations: 64,
            translation_eps_m: 1e-5,
            rotation_eps_rad: 1e-6,
            neighbours: 10,
            degenerate_ratio: 1e-3,
            robust_kernel_m: 0.0,
            free: Directions::All,
        }
    }
}

impl IcpOptions {
    fn check(&self) -> Result<(), FuseError> {
        FuseError::check_positive("max_correspondence_m", self.max_correspondence_m)?;
        FuseError::check_range("translation_eps_m", self.translation_eps_m, 0.0, f64::MAX, "finite and >= 0")?;
        FuseError::check_range("rotation_eps_rad", self.rotation_eps_rad, 0.0, f64::MAX, "finite and >= 0")?;
        FuseError::check_range("neighbours", self.neighbours as f64, 3.0, f64::MAX, ">= 3")?;
        FuseError::check_range("degenerate_ratio", self.degenerate_ratio, 0.0, 1.0, "in [0, 1]")
    }
}

/// What [`icp`] found (see the module docs for the curve).
#[derive(Debug, Clone, PartialEq)]
pub struct IcpResult {
    pub target_from_source: Isometry3<f64>,
    /// Updates applied.
    pub iterations: usize,
    /// Stopped on the update-size test (not on the iteration limit or a lack of pairs).
    pub converged: bool,
    pub curve_m: Vec<f64>,
    pub rmse_m: f64,
    pub fitness: f64,
    /// Pairs under the final transform.
    pub correspondences: usize,
    /// Directions held in the last update (0 to 6; see the module docs).
    pub unconstrained: usize,
    /// Finite source and target points used.
    pub source_points: usize,
    pub target_points: usize,
}

/// A target prepared once for any number of [`icp`] calls: its KD-tree and local planes.
#[derive(Debug)]
pub struct IcpTarget {
    /// Finite target points, in the input frame.
    points: Vec<[f64; 3]>,
    tree: KdTree,
    normals: Vec<Option<[f64; 3]>>,
}

impl IcpTarget {
    /// Indexes the finite `points` and estimates their local planes from `neighbours`
    /// nearest neighbours.
    ///
    /// # Errors
    /// [`FuseError::TooFewPoints`] for fewer than 3 finite points;
    /// [`FuseError::InvalidParameter`] for `neighbours < 3`.
    pub fn new(points: &[[f64; 3]], neighbours: usize) -> Result<Self, FuseError> {
        FuseError::check_range("neighbours", neighbours as f64, 3.0, f64::MAX, ">= 3")?;
        let points = finite(points);
        if points.len() < 3 {
            return Err(FuseError::TooFewPoints {
                cloud: CloudRole::Target,
                step: "ICP",
                points: points.len(),
                needed: 3,
            });
        }
        let tree = KdTree::from_f64(&points);
        let normals = local_normals(&tree, neighbours);
        Ok(IcpTarget { points, tree, normals })
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// The finite points, in spatial (Morton) order: every ICP iteration queries the tree
/// from each source point, and the target's points and planes are read by tree index, so
/// neighbouring points next to each other keep both in cache (the inputs come in voxel
/// key order, which jumps across the cloud at every row).
fn finite(points: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let kept: Vec<[f64; 3]> = points.iter().copied().filter(|p| p.iter().all(|c| c.is_finite())).collect();
    spatial_order_f64(&kept).into_iter().map(|i| kept[i as usize]).collect()
}

/// [`icp`] with a target built for this call.
///
/// # Errors
/// As [`IcpTarget::new`] and [`icp`].
pub fn register(
    source: &[[f64; 3]],
    target: &[[f64; 3]],
    init: &Isometry3<f64>,
    opts: &IcpOptions,
) -> Result<IcpResult, FuseError> {
    icp(source, &IcpTarget::new(target, opts.neighbours)?, init, opts)
}

/// Per-chunk sums; added in chunk order.
#[derive(Clone, Copy)]
struct Sums {
    h: Matrix6<f64>,
    g: Vector6<f64>,
    info: Matrix6<f64>,
    sse: f64,
    pairs: usize,
}

impl Sums {
    fn zero() -> Self {
        Sums { h: Matrix6::zeros(), g: Vector6::zeros(), info: Matrix6::zeros(), sse: 0.0, pairs: 0 }
    }

    fn add(&mut self, o: &Sums) {
        self.h += o.h;
        self.g += o.g;
        self.info += o.info;
        self.sse += o.sse;
        self.pairs += o.pairs;
    }
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Plane-like GICP covariance of a unit normal (identity where there is no plane).
fn plane_covariance(n: Option<Vector3<f64>>) -> Matrix3<f64> {
    match n {
        Some(n) => Matrix3::identity() - (1.0 - GICP_EPSILON) * n * n.transpose(),
        None => Matrix3::identity(),
    }
}

/// Refines `init` (`target_from_source`) by ICP (see the module docs).
///
/// # Errors
/// [`FuseError::TooFewPoints`] for fewer than 3 finite source points;
/// [`FuseError::InvalidParameter`] for bad options.
pub fn icp(
    source: &[[f64; 3]],
    target: &IcpTarget,
    init: &Isometry3<f64>,
    opts: &IcpOptions,
) -> Result<IcpResult, FuseError> {
    icp_until(source, target, init, opts, |_| false).map(|(r, _)| r)
}

/// [`icp`] that also stops right after an update whose transform satisfies `stop`; the flag
/// says whether it did. The result's transform is then that update's, and its curve,
/// fitness and pairs are those of the transform before it (the pairs of the new one are
/// never searched: the caller stops because it needs no more).
///
/// # Errors
/// As [`icp`].
pub fn icp_until(
    source: &[[f64; 3]],
    target: &IcpTarget,
    init: &Isometry3<f64>,
    opts: &IcpOptions,
    mut stop: impl FnMut(&Isometry3<f64>) -> bool,
) -> Result<(IcpResult, bool), FuseError> {
    opts.check()?;
    let source = finite(source);
    if source.len() < 3 {
        return Err(FuseError::TooFewPoints { cloud: CloudRole::Source, step: "ICP", points: source.len(), needed: 3 });
    }
    let source_normals: Vec<Option<[f64; 3]>> = if opts.method == Method::Gicp {
        local_normals(&KdTree::from_f64(&source), opts.neighbours)
    } else {
        Vec::new()
    };

    // Pivot of the updates: the source centroid, wherever the current transform puts it
    // (so that on a plane, roll and pitch do not slide the points along it); scale: the
    // source's RMS radius about it.
    let centroid = source.iter().map(|p| Vector3::from(*p)).sum::<Vector3<f64>>() / source.len() as f64;
    let radius = (source.iter().map(|p| (Vector3::from(*p) - centroid).norm_squared()).sum::<f64>()
        / source.len() as f64)
        .sqrt()
        .max(1e-3);

    let max_d2 = opts.max_correspondence_m * opts.max_correspondence_m;
    let search_r = (opts.max_correspondence_m * (1.0 + 1e-4) + 1e-6) as f32;
    // Each source point's partner in the last pass (`NO_PARTNER`: none): the next pass's
    // search starts from it (`KdTree::nearest_within_from`, the same answer).
    let mut partners = vec![NO_PARTNER; source.len()];
    let accumulate = |t: &Isometry3<f64>, partners: &mut [u32]| -> Sums {
        let pivot = (t * Point3::from(centroid)).coords;
        let rotation = t.rotation.to_rotation_matrix().into_inner();
        let chunks: Vec<Sums> = source
            .par_chunks(CHUNK)
            .zip(partners.par_chunks_mut(CHUNK))
            .enumerate()
            .map(|(c, (chunk, partner))| {
                let mut s = Sums::zero();
                for (j, p) in chunk.iter().enumerate() {
                    let pt = t * Point3::from(*p);
                    // Bounded search (a little wider than the f64 test below, for the f32
                    // local frame): a point without a partner costs a few tree nodes.
                    let local = target.tree.to_local([pt.x, pt.y, pt.z]);
                    let Some(nb) = target.tree.nearest_within_from(local, search_r, partner[j]) else {
                        partner[j] = NO_PARTNER;
                        continue;
                    };
                    partner[j] = nb.index;
                    let q = Vector3::from(target.points[nb.index as usize]);
                    let d = q - pt.coords;
                    let d2 = d.norm_squared();
                    if d2 > max_d2 {
                        continue;
                    }
                    let nq = target.normals[nb.index as usize].map(Vector3::from);
                    let m = match (opts.method, nq) {
                        (Method::PointToPoint, _) | (Method::PointToPlane, None) => Matrix3::identity(),
                        (Method::PointToPlane, Some(n)) => n * n.transpose(),
                        (Method::Gicp, _) => {
                            let np = source_normals[c * CHUNK + j].map(|n| rotation * Vector3::from(n));
                            let cov = plane_covariance(nq) + plane_covariance(np);
                            cov.try_inverse().unwrap_or_else(Matrix3::identity)
                        }
                    };
                    let arm = pt.coords - pivot;
                    // J = [[arm]x, -I]; rows of Jᵀ M: [[arm]xᵀ M; -M].
                    let sk = skew(&arm);
                    let top = sk.transpose() * m; // 3x3
                    let hm_rr = top * sk;
                    let hm_rt = -top;
                    let hm_tt = m;
                    let mut h = Matrix6::zeros();
                    h.fixed_view_mut::<3, 3>(0, 0).copy_from(&hm_rr);
                    h.fixed_view_mut::<3, 3>(0, 3).copy_from(&hm_rt);
                    h.fixed_view_mut::<3, 3>(3, 0).copy_from(&hm_rt.transpose());
                    h.fixed_view_mut::<3, 3>(3, 3).copy_from(&hm_tt);
                    let w = if opts.robust_kernel_m > 0.0 {
                        let k2 = opts.robust_kernel_m * opts.robust_kernel_m;
                        (k2 / (k2 + d2)).powi(2)
                    } else {
                        1.0
                    };
                    s.h += h * w;
                    let gr = top * d;
                    let gt = -(m * d);
                    s.g += Vector6::new(gr.x, gr.y, gr.z, gt.x, gt.y, gt.z) * w;
                    if let Some(n) = nq {
                        let a = arm.cross(&n) / radius;
                        let j6 = Vector6::new(a.x, a.y, a.z, n.x, n.y, n.z);
                        s.info += j6 * j6.transpose();
                    }
                    s.sse += d2;
                    s.pairs += 1;
                }
                s
            })
            .collect();
        let mut total = Sums::zero();
        for c in &chunks {
            total.add(c);
        }
        total
    };

    let mut t = *init;
    let mut curve = Vec::new();
    let mut iterations = 0;
    let mut converged = false;
    let mut unconstrained = 0;
    let mut history: std::collections::VecDeque<Isometry3<f64>> = std::collections::VecDeque::new();
    let mut sums = accumulate(&t, &mut partners);
    let mut stopped = false;
    loop {
        curve.push(rmse(&sums));
        if iterations >= opts.max_iterations || converged || sums.pairs < MIN_PAIRS {
            break;
        }
        let Some((step, held)) = solve(&sums, radius, opts.degenerate_ratio, opts.free.mask()) else { break };
        unconstrained = held;
        let (omega, v) = (Vector3::new(step[0], step[1], step[2]), Vector3::new(step[3], step[4], step[5]));
        let pivot = (t * Point3::from(centroid)).coords;
        let about_pivot = Translation3::from(pivot + v)
            * Isometry3::from_parts(Translation3::identity(), nalgebra::UnitQuaternion::from_scaled_axis(omega))
            * Translation3::from(-pivot);
        history.push_back(t);
        if history.len() > CYCLE_WINDOW {
            history.pop_front();
        }
        t = about_pivot * t;
        iterations += 1;
        if stop(&t) {
            stopped = true;
            break;
        }
        let close = |a: &Isometry3<f64>| {
            let d = a.inverse() * t;
            d.rotation.angle() < opts.rotation_eps_rad && d.translation.vector.norm() < opts.translation_eps_m
        };
        converged =
            (omega.norm() < opts.rotation_eps_rad && v.norm() < opts.translation_eps_m) || history.iter().any(close);
        sums = accumulate(&t, &mut partners);
    }
    let result = IcpResult {
        target_from_source: t,
        iterations,
        converged,
        rmse_m: curve.last().copied().unwrap_or(f64::NAN),
        curve_m: curve,
        fitness: sums.pairs as f64 / source.len() as f64,
        correspondences: sums.pairs,
        unconstrained,
        source_points: source.len(),
        target_points: target.len(),
    };
    Ok((result, stopped))
}

fn rmse(s: &Sums) -> f64 {
    if s.pairs == 0 {
        f64::NAN
    } else {
        (s.sse / s.pairs as f64).sqrt()
    }
}

/// The Gauss–Newton step `(ω, v)` in the constrained subspace of the `free` unknowns and
/// the number of free directions held as unconstrained; `None` when the reduced system
/// cannot be solved.
fn solve(s: &Sums, radius: f64, degenerate_ratio: f64, free: [bool; 6]) -> Option<(Vector6<f64>, usize)> {
    // Scaled unknowns (radius·ω, v).
    let scale = Vector6::new(1.0 / radius, 1.0 / radius, 1.0 / radius, 1.0, 1.0, 1.0);
    let sm = Matrix6::from_diagonal(&scale);
    let h = sm * s.h * sm;
    let g = sm * s.g;
    // The information that decides which directions are constrained: the geometric one
    // where normals exist, else the system itself.
    let info = if s.info.amax() > 0.0 { s.info } else { h };
    let idx: Vec<usize> = (0..6).filter(|&i| free[i]).collect();
    let info_free = DMatrix::from_fn(idx.len(), idx.len(), |r, c| info[(idx[r], idx[c])]);
    let eig = SymmetricEigen::new(info_free);
    let max = eig.eigenvalues.max();
    if !max.is_finite() || max <= 0.0 {
        return None;
    }
    let keep: Vec<usize> = (0..idx.len()).filter(|&i| eig.eigenvalues[i] >= degenerate_ratio * max).collect();
    // The kept eigenvectors, with zeros in the held unknowns.
    let mut q = DMatrix::zeros(6, keep.len());
    for (c, &k) in keep.iter().enumerate() {
        for (r, &i) in idx.iter().enumerate() {
            q[(i, c)] = eig.eigenvectors[(r, k)];
        }
    }
    let hd = DMatrix::from_fn(6, 6, |r, c| h[(r, c)]);
    let gd = DVector::from_fn(6, |r, _| g[r]);
    let hr = q.transpose() * &hd * &q;
    let gr = q.transpose() * gd;
    let y = hr.cholesky()?.solve(&(-gr));
    let x = q * y;
    let step = Vector6::from_fn(|r, _| x[r] * scale[r]);
    step.iter().all(|v| v.is_finite()).then_some((step, idx.len() - keep.len()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transform::{apply, rotation_difference_rad, translation_difference_m};
    use nalgebra::UnitQuaternion;

    /// A box corner: floor and two walls, 5 cm grid.
    fn corner() -> Vec<[f64; 3]> {
        let mut v = Vec::new();
        for i in 0..60 {
            for j in 0..60 {
                let (a, b) = (i as f64 * 0.05, j as f64 * 0.05);
                v.push([a, b, 0.0]);
                v.push([a, 0.0, b + 0.05]);
                v.push([0.0, a + 0.05, b + 0.05]);
            }
        }
        v
    }

    fn truth() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.015, -0.01, 0.008),
            UnitQuaternion::from_euler_angles(0.002, -0.003, 0.005),
        )
    }

    #[test]
    fn every_variant_recovers_a_small_motion() {
        let target = corner();
        let t = truth();
        let source: Vec<[f64; 3]> = target.iter().map(|&p| apply(&t.inverse(), p)).collect();
        for method in [Method::PointToPoint, Method::PointToPlane, Method::Gicp] {
            let opts = IcpOptions { method, max_correspondence_m: 0.5, max_iterations: 100, ..Default::default() };
            let r = register(&source, &target, &Isometry3::identity(), &opts).unwrap();
            let (dr, dt) = (
                rotation_difference_rad(&r.target_from_source, &t),
                translation_difference_m(&r.target_from_source, &t),
            );
            assert!(dr < 1e-6 && dt < 1e-5, "{method}: {dr} rad, {dt} m after {} iterations", r.iterations);
            assert_eq!(r.curve_m.len(), r.iterations + 1);
            assert!(r.rmse_m < 1e-5 && r.fitness > 0.99, "{method}: {r:?}");
            assert_eq!(r.unconstrained, 0);
        }
    }

    #[test]
    fn held_directions_keep_their_start_value() {
        let target = corner();
        let t = truth();
        let source: Vec<[f64; 3]> = target.iter().map(|&p| apply(&t.inverse(), p)).collect();
        let base = IcpOptions { max_correspondence_m: 0.5, max_iterations: 100, ..Default::default() };
        // Vertical: roll, pitch and z move; the pivot (the source centroid) keeps x and y,
        // and yaw stays but for the second-order yaw of composed roll and pitch steps.
        let v = register(&source, &target, &Isometry3::identity(), &IcpOptions { free: Directions::Vertical, ..base })
            .unwrap();
        let (_, _, yaw) = v.target_from_source.rotation.euler_angles();
        assert!(yaw.abs() < 1e-5, "yaw moved: {yaw}");
        let c = source.iter().map(|p| Vector3::from(*p)).sum::<Vector3<f64>>() / source.len() as f64;
        let moved = v.target_from_source * Point3::from(c);
        assert!((moved.x - c.x).abs() < 1e-9 && (moved.y - c.y).abs() < 1e-9, "{moved} from {c}");
        assert!(v.iterations > 0 && v.unconstrained == 0);
        // Horizontal from the vertical result: tilt stays, the fit improves.
        let h = register(&source, &target, &v.target_from_source, &IcpOptions { free: Directions::Horizontal, ..base })
            .unwrap();
        let (roll0, pitch0, _) = v.target_from_source.rotation.euler_angles();
        let (roll1, pitch1, _) = h.target_from_source.rotation.euler_angles();
        assert!((roll0 - roll1).abs() < 1e-4 && (pitch0 - pitch1).abs() < 1e-4, "tilt moved");
        assert!(h.rmse_m < v.rmse_m, "{} !< {}", h.rmse_m, v.rmse_m);
    }

    #[test]
    fn a_plane_holds_its_in_plane_directions() {
        let target: Vec<[f64; 3]> =
            (0..50).flat_map(|i| (0..50).map(move |j| [i as f64 * 0.1, j as f64 * 0.1, 0.0])).collect();
        // Lifted by 5 cm and shifted in-plane by 3 cm: only the lift can be seen.
        let shift = Isometry3::translation(0.03, 0.0, 0.05);
        let source: Vec<[f64; 3]> = target.iter().map(|&p| apply(&shift, p)).collect();
        for method in [Method::PointToPlane, Method::Gicp, Method::PointToPoint] {
            let r = register(&source, &target, &Isometry3::identity(), &IcpOptions { method, ..Default::default() })
                .unwrap();
            assert_eq!(r.unconstrained, 3, "{method}");
            let tr = r.target_from_source.translation.vector;
            assert!(tr.z.abs() > 0.0499 && tr.z.abs() < 0.0501, "{method}: {tr:?} {r:?}");
            assert!(tr.x.abs() < 1e-6 && tr.y.abs() < 1e-6, "{method}: in-plane held: {tr:?} {r:?}");
        }
    }

    #[test]
    fn same_result_on_one_thread_and_the_pool() {
        let target = corner();
        let source: Vec<[f64; 3]> = target.iter().map(|&p| apply(&truth().inverse(), p)).collect();
        let opts = IcpOptions { max_iterations: 5, ..Default::default() };
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let one = pool.install(|| register(&source, &target, &Isometry3::identity(), &opts).unwrap());
        let many = register(&source, &target, &Isometry3::identity(), &opts).unwrap();
        assert_eq!(one, many);
    }

    #[test]
    fn no_overlap_gives_no_pairs_not_a_transform() {
        let target = corner();
        let far = Isometry3::translation(100.0, 0.0, 0.0);
        let r = register(&target, &target, &far, &IcpOptions::default()).unwrap();
        assert_eq!(r.iterations, 0);
        assert_eq!(r.fitness, 0.0);
        assert!(r.rmse_m.is_nan());
        assert_eq!(r.target_from_source, far);
    }

    #[test]
    fn too_few_points_is_an_error() {
        let e = register(&[[0.0; 3]; 2], &corner(), &Isometry3::identity(), &IcpOptions::default());
        assert!(matches!(e, Err(FuseError::TooFewPoints { cloud: CloudRole::Source, .. })));
        let e = register(&corner(), &[[f64::NAN; 3]; 10], &Isometry3::identity(), &IcpOptions::default());
        assert!(matches!(e, Err(FuseError::TooFewPoints { cloud: CloudRole::Target, points: 0, .. })));
    }
}
