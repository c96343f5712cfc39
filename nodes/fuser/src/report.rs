//! [`FuseReport`]: what a fusion did, serialised as the command's `R.json`:
//!
//! ```text
//! { "transform_target_from_source": [[4 × 4 row-major]],
//!   "transforms": {"road": ..., "non_road": ...} | null,
//!   "coarse": {...}, "fine": [{"class", "iterations", "curve_m", "rmse_m", "fitness", ...}],
//!   "degenerate": bool, "reason"?: "...", "timings_s": {...},
//!   "dropped": {"source_non_finite": n, "target_non_finite": m},
//!   "points": {"source": n, "target": m, "output": k}, "config": {...} }
//! ```
//!
//! Invariant: `points.output == points.source + points.target − Σ dropped` (nothing is lost
//! silently). Undefined numbers (the RMSE of a step without pairs) are written as `null`.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::coarse::CoarseResult;
use crate::config::FuseConfig;
use crate::icp::{IcpResult, Method};
use crate::transform::to_rows;

/// A transform in the report: four rows of four.
pub type Rows = [[f64; 4]; 4];

/// The whole report (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FuseReport {
    /// The all-class estimate: the one transform between the two frames (`map → uav_map`).
    pub transform_target_from_source: Rows,
    /// The per-class transforms actually applied, when the per-class steps ran.
    pub transforms: Option<ClassTransforms>,
    pub coarse: CoarseReport,
    pub fine: Vec<FineReport>,
    pub degenerate: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Seconds per stage (`preprocess`, `coarse`, `fine_all`, `fine_road`, `fine_facade`,
    /// `apply`, `total`), from the injected clock.
    pub timings_s: BTreeMap<String, f64>,
    pub dropped: Dropped,
    pub points: Points,
    pub config: FuseConfig,
}

/// The transforms applied per class group.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClassTransforms {
    /// Applied to the road classes.
    pub road: Rows,
    /// Applied to every other point.
    pub non_road: Rows,
}

/// Points dropped from the output, by reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
pub struct Dropped {
    /// A NaN or infinite coordinate.
    pub source_non_finite: usize,
    pub target_non_finite: usize,
}

impl Dropped {
    pub fn total(&self) -> usize {
        self.source_non_finite + self.target_non_finite
    }
}

/// Point counts in and out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Points {
    pub source: usize,
    pub target: usize,
    pub output: usize,
}

/// The coarse step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CoarseReport {
    pub enabled: bool,
    pub voxel_m: f64,
    pub source_points: usize,
    pub target_points: usize,
    pub correspondences: usize,
    pub mutual: bool,
    pub iterations: usize,
    pub inliers: usize,
    /// Overlap score of the winner (see [`crate::coarse`]).
    pub score: f64,
    pub fitness: f64,
    pub runner_up: Option<RunnerUpReport>,
    pub ambiguous: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub transform_target_from_source: Option<Rows>,
}

impl CoarseReport {
    /// The report of a skipped coarse step.
    pub fn disabled(voxel_m: f64) -> Self {
        CoarseReport {
            enabled: false,
            voxel_m,
            source_points: 0,
            target_points: 0,
            correspondences: 0,
            mutual: false,
            iterations: 0,
            inliers: 0,
            score: 0.0,
            fitness: 0.0,
            runner_up: None,
            ambiguous: false,
            reason: None,
            transform_target_from_source: None,
        }
    }

    /// The report of a coarse result whose transform, in the caller's frame, is `t`.
    pub fn from_result(r: &CoarseResult, voxel_m: f64, t: &nalgebra::Isometry3<f64>) -> Self {
        CoarseReport {
            enabled: true,
            voxel_m,
            source_points: r.source_points,
            target_points: r.target_points,
            correspondences: r.correspondences,
            mutual: r.mutual,
            iterations: r.iterations,
            inliers: r.best.inliers,
            score: r.best.score,
            fitness: r.best.fitness,
            runner_up: r.runner_up.map(|u| RunnerUpReport {
                inliers: u.candidate.inliers,
                score: u.candidate.score,
                fitness: u.candidate.fitness,
                rotation_difference_deg: u.rotation_difference_rad.to_degrees(),
                translation_difference_m: u.translation_difference_m,
            }),
            ambiguous: r.ambiguous,
            reason: r.degenerate.clone(),
            transform_target_from_source: Some(to_rows(t)),
        }
    }
}

/// The best hypothesis distinct from the winner.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RunnerUpReport {
    pub inliers: usize,
    pub score: f64,
    pub fitness: f64,
    pub rotation_difference_deg: f64,
    pub translation_difference_m: f64,
}

/// One fine step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FineReport {
    /// `all`, `road_surface` or `building_facade`.
    pub class: String,
    pub method: Method,
    pub source_points: usize,
    pub target_points: usize,
    pub iterations: usize,
    pub converged: bool,
    /// RMSE (m) after 0, 1, … updates (see [`crate::icp`]).
    pub curve_m: Vec<f64>,
    pub rmse_m: f64,
    pub fitness: f64,
    pub unconstrained_directions: usize,
    pub transform_target_from_source: Option<Rows>,
    /// Why the step did not run (its points then get the all-class transform).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skipped: Option<String>,
}

impl FineReport {
    /// The report of a step that ran; `t` is its transform in the caller's frame.
    pub fn ran(class: &str, method: Method, r: &IcpResult, t: &nalgebra::Isometry3<f64>) -> Self {
        FineReport {
            class: class.to_string(),
            method,
            source_points: r.source_points,
            target_points: r.target_points,
            iterations: r.iterations,
            converged: r.converged,
            curve_m: r.curve_m.clone(),
            rmse_m: r.rmse_m,
            fitness: r.fitness,
            unconstrained_directions: r.unconstrained,
            transform_target_from_source: Some(to_rows(t)),
            skipped: None,
        }
    }

    /// The report of a step that did not run.
    pub fn skipped(class: &str, method: Method, source_points: usize, target_points: usize, why: String) -> Self {
        FineReport {
            class: class.to_string(),
            method,
            source_points,
            target_points,
            iterations: 0,
            converged: false,
            curve_m: Vec::new(),
            rmse_m: f64::NAN,
            fitness: 0.0,
            unconstrained_directions: 0,
            transform_target_from_source: None,
            skipped: Some(why),
        }
    }
}
