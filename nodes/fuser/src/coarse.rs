//! Coarse registration from an unknown start: FPFH correspondences ([`crate::features`]),
//! RANSAC over 3-point minimal rigid solutions, and a verification that refuses to pick
//! one of several equally good answers.
//!
//! **RANSAC.** Each hypothesis samples 3 distinct correspondences (2 for levelled clouds,
//! below); a sample is rejected
//! before it is solved when a pair of its edges differs in length between source and target
//! by more than `1 − edge_similarity` (a rigid motion keeps lengths; Open3D's
//! `CorrespondenceCheckerBasedOnEdgeLength`) or an edge is shorter than the inlier
//! threshold (an ill-conditioned triangle). The Kabsch solution of the three pairs
//! ([`crate::transform::rigid_from_pairs`]) is scored by its number of inlier
//! correspondences (residual below `inlier_threshold_m`). The loop runs in rounds of
//! [`ROUND`] hypotheses and stops once `N = log(1 − confidence) / log(1 − w³)` hypotheses
//! have been drawn, `w` being the best inlier ratio so far (at least `min_iterations`, at
//! most `max_iterations`).
//!
//! **Levelled clouds.** A laser cloud georeferenced by GNSS/INS and a georeferenced image
//! cloud are both gravity-aligned to within a degree or so. With `max_tilt_rad` set, a
//! hypothesis is the yaw and translation of 2 pairs (the yaw turns the horizontal part of
//! the source edge onto the target's; the edges must climb alike), every candidate tilting
//! more than the bound is rejected, and the few remaining degrees of tilt are left to the
//! polishing ICP. An all-inlier sample then has probability `w²` instead of `w³`: on a road
//! scene of planes, poles and edges where 1 % of FPFH matches are right, that is the
//! difference between 7·10⁴ and 7·10⁶ hypotheses for 99.9 % confidence.
//!
//! **Determinism.** Hypothesis `i` draws from its own ChaCha8 stream (`seed`, stream `i`),
//! rounds are fixed in size and results are merged in hypothesis order, so the answer is
//! the same for any thread count.
//!
//! **Symmetric scenes (the choice made here).** On an intersection, road points alone led
//! Open3D's RANSAC to a confident 180° flip: a near-symmetric scene has two (or four)
//! transforms that explain the data almost equally well, and any estimator that returns
//! only its best one — including a certifiably optimal one such as TEASER++, which
//! certifies the *optimum*, not its *margin* — can return the wrong twin with full
//! confidence. So instead of trusting one winner this module:
//!
//! 1. uses the points of *all* classes (the caller passes the whole cloud, not the road),
//!    because façades, poles and trees break the symmetry that the road has;
//! 2. keeps the best hypothesis of every distinct *mode* (modes differ by more than
//!    `distinct_rotation_rad` in rotation or `distinct_translation_m` in where they put the
//!    source centroid), refits the best `verify_modes` of them on all their inliers, and
//!    polishes each by a few point-to-plane ICP iterations on the downsampled clouds
//!    (`refine_iterations`), and scores each by its overlap with the whole target: `Σ max(0, 1 − d²/τ²)` over all
//!    downsampled source points, `d` the distance to the nearest target point and `τ` the
//!    inlier threshold (a truncated quadratic, as MSAC). Modes are verified in order, and a
//!    mode whose polish enters the basin of one verified before it (the source centroid
//!    within `τ/2` of where that one puts it, and the rotation between them moving a point
//!    at the source's RMS radius by at most `τ/2`: `Scene::same_basin`) stops there
//!    and is merged into it: both have found the same answer, and polishing it to the end
//!    would only repeat the work (on the 3DMatch pair all six modes end in one, 2–3
//!    iterations after they start; on a road scene, whose modes are distinct, nothing merges);
//! 3. reports the runner-up mode (its score, and its rotation and translation difference to
//!    the winner) and marks the result **ambiguous** when the runner-up scores at least
//!    `ambiguity_ratio` of the winner: the caller then says `degenerate: true` instead of
//!    registering with a coin flip;
//! 4. optionally takes a [`Prior`] (an initial transform from GNSS/INS, or a previous
//!    registration) and rejects every hypothesis farther from it than its bounds: with a
//!    prior good to a few tens of degrees the twin of a symmetric scene is never sampled.
//!    The prior itself is always verified as a candidate.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use tjy_cloud::KdTree;

use crate::features::{compute_features, match_features, FeatureCloud, FeatureOptions, MatchOptions};
use crate::icp::{icp_until, IcpOptions, IcpTarget, Method};
use crate::transform::{rigid_from_pairs, rotation_difference_rad};
use crate::{CloudRole, FuseError};

/// Hypotheses per round (the early-exit test runs between rounds).
pub const ROUND: usize = 1024;

/// Modes kept while sampling.
const MAX_MODES: usize = 32;

/// Refit passes (inliers → Kabsch) of a verified mode.
const REFIT_PASSES: usize = 5;

/// Neighbours of the normals of the polishing ICP (on the coarse voxel grid).
const REFINE_NEIGHBOURS: usize = 10;

/// A bound on the answer: hypotheses farther than this from `target_from_source` are
/// rejected (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prior {
    pub target_from_source: Isometry3<f64>,
    pub max_rotation_rad: f64,
    /// Bound on how far a hypothesis moves the source centroid from where the prior puts it.
    pub max_translation_m: f64,
}

/// Parameters of [`coarse_register`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoarseOptions {
    pub features: FeatureOptions,
    pub matching: MatchOptions,
    /// When mutual matching leaves fewer correspondences than this, one-way matches are used.
    pub min_correspondences: usize,
    /// Inlier residual (m); also the overlap scale `τ`.
    pub inlier_threshold_m: f64,
    pub edge_similarity: f64,
    pub confidence: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    pub seed: u64,
    pub verify_modes: usize,
    pub distinct_rotation_rad: f64,
    pub distinct_translation_m: f64,
    pub ambiguity_ratio: f64,
    /// Fewest inlier correspondences of an acceptable answer.
    pub min_inliers: usize,
    /// Point-to-plane ICP iterations on the downsampled clouds that polish each verified
    /// mode before it is scored (0: none), so that modes are compared at their best.
    pub refine_iterations: usize,
    /// Both clouds are levelled (in gravity-aligned frames) to within this tilt (rad):
    /// hypotheses come from 2-point yaw-and-translation solutions and every candidate
    /// tilting more is rejected. `None`: any rotation, 3-point solutions.
    pub max_tilt_rad: Option<f64>,
    pub prior: Option<Prior>,
}

impl CoarseOptions {
    /// Defaults scaled to a voxel of `voxel_m` (inliers within 1.5 voxels, as Open3D's
    /// tutorial; modes distinct beyond 10° or 5 inlier thresholds).
    pub fn for_voxel(voxel_m: f64) -> Self {
        let tau = 1.5 * voxel_m;
        CoarseOptions {
            features: FeatureOptions::for_voxel(voxel_m),
            matching: MatchOptions::default(),
            min_correspondences: 100,
            inlier_threshold_m: tau,
            edge_similarity: 0.9,
            confidence: 0.999,
            min_iterations: 4 * ROUND,
            max_iterations: 100_000,
            seed: 0,
            verify_modes: 6,
            distinct_rotation_rad: 10f64.to_radians(),
            distinct_translation_m: 5.0 * tau,
            ambiguity_ratio: 0.9,
            min_inliers: 6,
            refine_iterations: 15,
            max_tilt_rad: None,
            prior: None,
        }
    }

    fn check(&self) -> Result<(), FuseError> {
        FuseError::check_positive("inlier_threshold_m", self.inlier_threshold_m)?;
        FuseError::check_range("edge_similarity", self.edge_similarity, 0.0, 1.0, "in [0, 1]")?;
        FuseError::check_range("confidence", self.confidence, 0.0, 1.0 - 1e-12, "in [0, 1)")?;
        FuseError::check_range("ambiguity_ratio", self.ambiguity_ratio, 0.0, 1.0, "in [0, 1]")?;
        FuseError::check_positive("max_iterations", self.max_iterations as f64)?;
        FuseError::check_positive("verify_modes", self.verify_modes as f64)?;
        FuseError::check_range(
            "distinct_rotation_rad",
            self.distinct_rotation_rad,
            0.0,
            std::f64::consts::PI,
            "in [0, pi]",
        )?;
        FuseError::check_range("distinct_translation_m", self.distinct_translation_m, 0.0, f64::MAX, ">= 0")?;
        if let Some(p) = &self.prior {
            FuseError::check_range(
                "prior.max_rotation_rad",
                p.max_rotation_rad,
                0.0,
                std::f64::consts::PI,
                "in [0, pi]",
            )?;
            FuseError::check_range("prior.max_translation_m", p.max_translation_m, 0.0, f64::MAX, ">= 0")?;
        }
        Ok(())
    }
}

/// One verified candidate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    pub target_from_source: Isometry3<f64>,
    /// Inlier correspondences after the refit.
    pub inliers: usize,
    /// Overlap score (see the module docs), per downsampled source point, in `[0, 1]`.
    pub score: f64,
    /// Fraction of downsampled source points within the inlier threshold of the target.
    pub fitness: f64,
}

/// The runner-up mode, relative to the winner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunnerUp {
    pub candidate: Candidate,
    pub rotation_difference_rad: f64,
    /// Distance between where the two put the source centroid (m).
    pub translation_difference_m: f64,
}

/// What [`coarse_register`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct CoarseResult {
    pub best: Candidate,
    pub runner_up: Option<RunnerUp>,
    /// The runner-up scores at least `ambiguity_ratio` of the winner.
    pub ambiguous: bool,
    /// Why the answer must not be trusted (ambiguous, too few inliers), if so.
    pub degenerate: Option<String>,
    /// Downsampled points.
    pub source_points: usize,
    pub target_points: usize,
    pub correspondences: usize,
    /// Whether the correspondences are mutual (else one-way, see `min_correspondences`).
    pub mutual: bool,
    /// Hypotheses drawn.
    pub iterations: usize,
}

/// Coarse registration of `source` onto `target` (both in any common frame; see the module
/// docs).
///
/// # Errors
/// [`FuseError::InvalidParameter`] for bad options; [`FuseError::TooFewPoints`] when a
/// downsampled cloud has fewer than 3 points.
pub fn coarse_register(
    source: &[[f64; 3]],
    target: &[[f64; 3]],
    opts: &CoarseOptions,
) -> Result<CoarseResult, FuseError> {
    opts.check()?;
    let src = compute_features(source, &opts.features)?;
    let tgt = compute_features(target, &opts.features)?;
    for (cloud, f) in [(CloudRole::Source, &src), (CloudRole::Target, &tgt)] {
        if f.points.len() < 3 {
            return Err(FuseError::TooFewPoints {
                cloud,
                step: "coarse registration",
                points: f.points.len(),
                needed: 3,
            });
        }
    }
    let mut pairs = match_features(&src.fpfh, &tgt.fpfh, opts.matching);
    let mut mutual = opts.matching.mutual;
    if mutual && pairs.len() < opts.min_correspondences {
        pairs = match_features(&src.fpfh, &tgt.fpfh, MatchOptions { mutual: false, ..opts.matching });
        mutual = false;
    }
    ransac(&src, &tgt, &pairs, mutual, opts)
}

/// A mode: the best hypothesis seen in one region of SE(3).
#[derive(Debug, Clone, Copy)]
struct Mode {
    t: Isometry3<f64>,
    inliers: usize,
    /// Hypothesis index (ties: the earlier one wins).
    index: usize,
}

/// Verified-candidate bookkeeping shared by sampling and verification.
struct Scene<'a> {
    src: &'a FeatureCloud,
    tgt: &'a FeatureCloud,
    pairs: &'a [(u32, u32)],
    target_tree: KdTree,
    icp_target: Option<IcpTarget>,
    centroid: Vector3<f64>,
    /// RMS distance of the downsampled source points from `centroid`.
    radius: f64,
    tau2: f64,
    opts: &'a CoarseOptions,
}

impl Scene<'_> {
    fn pair(&self, k: usize) -> ([f64; 3], [f64; 3]) {
        let (s, t) = self.pairs[k];
        (self.src.points[s as usize], self.tgt.points[t as usize])
    }

    fn residual2(&self, t: &Isometry3<f64>, k: usize) -> f64 {
        let (s, q) = self.pair(k);
        (t * Point3::from(s) - Point3::from(q)).norm_squared()
    }

    fn count_inliers(&self, t: &Isometry3<f64>) -> usize {
        (0..self.pairs.len()).filter(|&k| self.residual2(t, k) < self.tau2).count()
    }

    /// Distance between where `a` and `b` put the source centroid.
    fn centroid_shift(&self, a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
        let c = Point3::from(self.centroid);
        (a * c - b * c).norm()
    }

    fn distinct(&self, a: &Isometry3<f64>, b: &Isometry3<f64>) -> bool {
        rotation_difference_rad(a, b) > self.opts.distinct_rotation_rad
            || self.centroid_shift(a, b) > self.opts.distinct_translation_m
    }

    /// `a` and `b` place the source alike: the centroid within `τ/2` and the rotation
    /// between them moving a point at the source's RMS radius by at most `τ/2`, so that
    /// ICP from either sees almost the same pairs and ends in the same optimum.
    fn same_basin(&self, a: &Isometry3<f64>, b: &Isometry3<f64>) -> bool {
        let half = 0.5 * self.tau2.sqrt();
        self.centroid_shift(a, b) <= half && rotation_difference_rad(a, b) * self.radius <= half
    }

    /// Within the prior and the tilt bound.
    fn within_bounds(&self, t: &Isometry3<f64>) -> bool {
        let level = self.opts.max_tilt_rad.is_none_or(|max| {
            let up = t.rotation * Vector3::z();
            up.z.clamp(-1.0, 1.0).acos() <= max
        });
        level
            && self.opts.prior.is_none_or(|p| {
                rotation_difference_rad(t, &p.target_from_source) <= p.max_rotation_rad
                    && self.centroid_shift(t, &p.target_from_source) <= p.max_translation_m
            })
    }

    /// Hypothesis `index`: a checked minimal solution (3 pairs, or 2 for levelled clouds),
    /// or `None` for a rejected sample.
    fn hypothesis(&self, index: usize) -> Option<Mode> {
        let n = self.pairs.len();
        let mut rng = ChaCha8Rng::seed_from_u64(self.opts.seed);
        rng.set_stream(index as u64);
        let a = rng.random_range(0..n);
        let mut b = rng.random_range(0..n - 1);
        if b >= a {
            b += 1;
        }
        let t = if self.opts.max_tilt_rad.is_some() {
            self.level_solution(self.pair(a), self.pair(b))?
        } else {
            let mut c = rng.random_range(0..n - 2);
            for lo in [a.min(b), a.max(b)] {
                if c >= lo {
                    c += 1;
                }
            }
            let sample = [self.pair(a), self.pair(b), self.pair(c)];
            for (i, j) in [(0, 1), (1, 2), (0, 2)] {
                if !self.edge_ok(sample[i], sample[j]) {
                    return None;
                }
            }
            rigid_from_pairs(sample)?
        };
        if !self.within_bounds(&t) {
            return None;
        }
        Some(Mode { t, inliers: self.count_inliers(&t), index })
    }

    /// The edge between two pairs is long enough and about as long in both clouds.
    fn edge_ok(&self, p: ([f64; 3], [f64; 3]), q: ([f64; 3], [f64; 3])) -> bool {
        let tau = self.tau2.sqrt();
        let (ls, lt) = (dist(p.0, q.0), dist(p.1, q.1));
        ls >= tau && lt >= tau && ls.min(lt) >= self.opts.edge_similarity * ls.max(lt)
    }

    /// The yaw-and-translation transform of two pairs, for levelled clouds: the yaw turns
    /// the source edge's horizontal direction onto the target's; `None` when the edge is
    /// short, differs in length, or climbs differently in the two clouds.
    fn level_solution(&self, p: ([f64; 3], [f64; 3]), q: ([f64; 3], [f64; 3])) -> Option<Isometry3<f64>> {
        if !self.edge_ok(p, q) {
            return None;
        }
        let tau = self.tau2.sqrt();
        let (ds, dt) = (Vector3::from(q.0) - Vector3::from(p.0), Vector3::from(q.1) - Vector3::from(p.1));
        if ds.xy().norm() < tau || dt.xy().norm() < tau || (ds.z - dt.z).abs() > tau {
            return None;
        }
        let yaw = dt.y.atan2(dt.x) - ds.y.atan2(ds.x);
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        let t = 0.5 * ((Vector3::from(p.1) - r * Vector3::from(p.0)) + (Vector3::from(q.1) - r * Vector3::from(q.0)));
        Some(Isometry3::from_parts(Translation3::from(t), r))
    }

    /// Adds `m` to the mode list (see the module docs); the list stays sorted by inliers
    /// (descending), then index.
    fn offer(&self, modes: &mut Vec<Mode>, m: Mode) {
        let better = |x: &Mode, y: &Mode| x.inliers > y.inliers || (x.inliers == y.inliers && x.index < y.index);
        if let Some(pos) = modes.iter().position(|o| !self.distinct(&o.t, &m.t)) {
            if better(&m, &modes[pos]) {
                modes[pos] = m;
            } else {
                return;
            }
        } else {
            modes.push(m);
        }
        modes.sort_by(|x, y| y.inliers.cmp(&x.inliers).then(x.index.cmp(&y.index)));
        modes.truncate(MAX_MODES);
    }

    /// Refit on inliers, polish, then score against the whole target; `None` when the
    /// candidate reaches the basin of one in `verified` (see the module docs).
    fn verify(&self, mut t: Isometry3<f64>, verified: &[Candidate]) -> Option<Candidate> {
        let merged = |t: &Isometry3<f64>| verified.iter().any(|c| self.same_basin(t, &c.target_from_source));
        for _ in 0..REFIT_PASSES {
            let inl: Vec<usize> = (0..self.pairs.len()).filter(|&k| self.residual2(&t, k) < self.tau2).collect();
            match rigid_from_pairs(inl.iter().map(|&k| self.pair(k)).collect::<Vec<_>>()) {
                Some(fit) if self.within_bounds(&fit) => t = fit,
                _ => break,
            }
        }
        if let Some(target) = &self.icp_target {
            let opts = IcpOptions {
                method: Method::PointToPlane,
                max_correspondence_m: 2.0 * self.tau2.sqrt(),
                max_iterations: self.opts.refine_iterations,
                neighbours: REFINE_NEIGHBOURS,
                ..IcpOptions::default()
            };
            if merged(&t) {
                return None;
            }
            if let Ok((r, stopped)) = icp_until(&self.src.points, target, &t, &opts, merged) {
                if stopped {
                    return None;
                }
                if r.fitness > 0.0 && self.within_bounds(&r.target_from_source) {
                    t = r.target_from_source;
                }
            }
        }
        let (score, fitness) = overlap(&self.src.points, &self.target_tree, &t, self.tau2);
        Some(Candidate { target_from_source: t, inliers: self.count_inliers(&t), score, fitness })
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Overlap score and fitness of `points` placed by `t` against `tree` (see the module docs).
pub(crate) fn overlap(points: &[[f64; 3]], tree: &KdTree, t: &Isometry3<f64>, tau2: f64) -> (f64, f64) {
    if points.is_empty() {
        return (0.0, 0.0);
    }
    let tau = (tau2.sqrt() * (1.0 + 1e-4) + 1e-6) as f32;
    let per_point: Vec<(f64, bool)> = points
        .par_iter()
        .map(|p| {
            let q = t * Point3::from(*p);
            // Only partners within τ score: a bounded search (see `KdTree::nearest_within`).
            match tree.nearest_within(tree.to_local([q.x, q.y, q.z]), tau) {
                Some(nb) => {
                    let d2 = f64::from(nb.dist2);
                    ((1.0 - d2 / tau2).max(0.0), d2 < tau2)
                }
                None => (0.0, false),
            }
        })
        .collect();
    let n = points.len() as f64;
    let score = per_point.iter().map(|x| x.0).sum::<f64>() / n;
    let fitness = per_point.iter().filter(|x| x.1).count() as f64 / n;
    (score, fitness)
}

/// The number of hypotheses that gives `confidence` of one all-inlier sample of `sample`
/// pairs at inlier ratio `w`.
fn needed_iterations(w: f64, sample: i32, confidence: f64, max: usize) -> usize {
    let p_good = w.powi(sample);
    if p_good >= 1.0 {
        return 1;
    }
    if p_good <= 0.0 {
        return max;
    }
    let n = (1.0 - confidence).ln() / (1.0 - p_good).ln();
    if n.is_finite() {
        (n.ceil() as usize).min(max)
    } else {
        max
    }
}

/// RANSAC and verification over given correspondences (see the module docs).
fn ransac(
    src: &FeatureCloud,
    tgt: &FeatureCloud,
    pairs: &[(u32, u32)],
    mutual: bool,
    opts: &CoarseOptions,
) -> Result<CoarseResult, FuseError> {
    let centroid = src.points.iter().map(|p| Vector3::from(*p)).sum::<Vector3<f64>>() / src.points.len() as f64;
    let radius = (src.points.iter().map(|p| (Vector3::from(*p) - centroid).norm_squared()).sum::<f64>()
        / src.points.len() as f64)
        .sqrt();
    let scene = Scene {
        src,
        tgt,
        pairs,
        target_tree: KdTree::from_f64(&tgt.points),
        icp_target: if opts.refine_iterations > 0 { IcpTarget::new(&tgt.points, REFINE_NEIGHBOURS).ok() } else { None },
        centroid,
        radius,
        tau2: opts.inlier_threshold_m * opts.inlier_threshold_m,
        opts,
    };
    let mut modes: Vec<Mode> = Vec::new();
    let mut drawn = 0;
    if pairs.len() >= 3 {
        let sample = if opts.max_tilt_rad.is_some() { 2 } else { 3 };
        let mut needed = opts.min_iterations.max(1).min(opts.max_iterations);
        while drawn < needed {
            let round = ROUND.min(opts.max_iterations - drawn);
            let found: Vec<Option<Mode>> =
                (drawn..drawn + round).into_par_iter().map(|i| scene.hypothesis(i)).collect();
            for m in found.into_iter().flatten() {
                scene.offer(&mut modes, m);
            }
            drawn += round;
            let w = modes.first().map_or(0.0, |m| m.inliers as f64 / pairs.len() as f64);
            needed = needed_iterations(w, sample, opts.confidence, opts.max_iterations)
                .max(opts.min_iterations)
                .min(opts.max_iterations);
        }
    }
    // Candidates: the best modes, and the prior.
    let mut starts: Vec<Isometry3<f64>> = modes.iter().take(opts.verify_modes).map(|m| m.t).collect();
    if let Some(p) = &opts.prior {
        starts.push(p.target_from_source);
    }
    let mut candidates: Vec<Candidate> = Vec::with_capacity(starts.len());
    for t in starts {
        if let Some(c) = scene.verify(t, &candidates) {
            candidates.push(c);
        }
    }
    candidates.sort_by(|a, b| b.score.total_cmp(&a.score).then(b.inliers.cmp(&a.inliers)));
    let result = |best: Candidate, runner_up: Option<RunnerUp>, degenerate: Option<String>| CoarseResult {
        best,
        ambiguous: runner_up.is_some_and(|r| r.candidate.score >= opts.ambiguity_ratio * best.score),
        runner_up,
        degenerate,
        source_points: src.points.len(),
        target_points: tgt.points.len(),
        correspondences: pairs.len(),
        mutual,
        iterations: drawn,
    };
    let Some(&best) = candidates.first() else {
        let none = Candidate { target_from_source: Isometry3::identity(), inliers: 0, score: 0.0, fitness: 0.0 };
        let why = format!("no overlap: no valid RANSAC hypothesis from {} correspondences", pairs.len());
        return Ok(result(none, None, Some(why)));
    };
    let runner_up =
        candidates.iter().skip(1).find(|c| scene.distinct(&c.target_from_source, &best.target_from_source)).map(|c| {
            RunnerUp {
                candidate: *c,
                rotation_difference_rad: rotation_difference_rad(&c.target_from_source, &best.target_from_source),
                translation_difference_m: scene.centroid_shift(&c.target_from_source, &best.target_from_source),
            }
        });
    let mut out = result(best, runner_up, None);
    if best.inliers < opts.min_inliers {
        out.degenerate = Some(format!(
            "no overlap: the best coarse hypothesis has {} inlier correspondences (at least {} needed)",
            best.inliers, opts.min_inliers
        ));
    } else if out.ambiguous {
        if let Some(r) = &out.runner_up {
            out.degenerate = Some(format!(
                "ambiguous (near-symmetric scene): a hypothesis {:.1}° and {:.2} m away scores {:.3} against the best {:.3}",
                r.rotation_difference_rad.to_degrees(),
                r.translation_difference_m,
                r.candidate.score,
                best.score
            ));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An L of two walls on a floor, sampled every 10 cm: no symmetry.
    fn corner() -> Vec<[f64; 3]> {
        let mut p = Vec::new();
        for i in 0..40 {
            for j in 0..30 {
                let (a, b) = (f64::from(i) * 0.1, f64::from(j) * 0.1);
                p.push([a, b, 0.0]);
                if j < 20 {
                    p.push([a, 0.0, b]);
                }
                if i < 30 {
                    p.push([0.0, b, f64::from(i) * 0.1]);
                }
            }
        }
        p
    }

    #[test]
    fn a_candidate_in_a_verified_basin_merges_and_a_distinct_one_does_not() {
        let pts = corner();
        let cloud = FeatureCloud { points: pts.clone(), fpfh: Vec::new() };
        let opts = CoarseOptions::for_voxel(0.1);
        let centroid = pts.iter().map(|p| Vector3::from(*p)).sum::<Vector3<f64>>() / pts.len() as f64;
        let radius =
            (pts.iter().map(|p| (Vector3::from(*p) - centroid).norm_squared()).sum::<f64>() / pts.len() as f64).sqrt();
        let scene = Scene {
            src: &cloud,
            tgt: &cloud,
            pairs: &[],
            target_tree: KdTree::from_f64(&pts),
            icp_target: IcpTarget::new(&pts, REFINE_NEIGHBOURS).ok(),
            centroid,
            radius,
            tau2: opts.inlier_threshold_m.powi(2),
            opts: &opts,
        };
        let near = |deg: f64, dx: f64| {
            Isometry3::from_parts(
                Translation3::new(dx, 0.02, 0.0),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), deg.to_radians()),
            )
        };
        let first = scene.verify(near(2.0, 0.03), &[]).expect("nothing verified yet: a candidate");
        assert!(rotation_difference_rad(&first.target_from_source, &Isometry3::identity()) < 1e-3);
        // A second start near the same answer polishes into its basin and merges ...
        assert_eq!(scene.verify(near(-3.0, -0.04), &[first]), None);
        // ... one far from it is verified on its own.
        assert!(scene.verify(near(90.0, 0.0), &[first]).is_some());
    }

    #[test]
    fn iteration_count_follows_the_inlier_ratio() {
        assert_eq!(needed_iterations(1.0, 3, 0.999, 100), 1);
        assert_eq!(needed_iterations(0.0, 3, 0.999, 100), 100);
        // w = 0.5: log(0.001) / log(7/8) = 51.7; with 2-point samples log(0.001) / log(3/4).
        assert_eq!(needed_iterations(0.5, 3, 0.999, 100_000), 52);
        assert_eq!(needed_iterations(0.5, 2, 0.999, 100_000), 25);
        assert_eq!(needed_iterations(0.01, 3, 0.999, 100_000), 100_000);
    }
}
