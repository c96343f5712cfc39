//! tjy_fuser: registration of the image cloud (source) onto the laser cloud (target), paper
//! §4, and their concatenation into one labelled cloud.
//!
//! - [`coarse`]: from an unknown start — FPFH correspondences ([`features`], exact search in
//!   descriptor space by [`feature_tree`]), RANSAC over 3-point rigid solutions, and a
//!   verification that reports the runner-up and flags near-symmetric scenes instead of
//!   returning a confident 180° flip;
//! - [`icp`]: point-to-point, point-to-plane and GICP on one Gauss–Newton solver, holding
//!   the directions the geometry does not constrain, with the per-iteration RMSE curve;
//! - [`fuse`](mod@fuse): the pipeline (coarse on all classes → all-class ICP → road and façade
//!   ICP ([`facade`]) → concatenation), configured by one [`FuseConfig`] and reported as a
//!   [`FuseReport`] (the command's `R.json`);
//! - [`transform`]: the 4×4 form, Kabsch, error measures.
//!
//! Transforms are named `target_from_source`: `p_target = target_from_source * p_source`.
//! Every step is deterministic: seeded RNG streams per RANSAC hypothesis, exact searches,
//! parallel sums in a fixed order — the same inputs give the same output bit for bit on any
//! number of threads. No middleware outside [`node`] (the graph adapter, like the `tjy fuse`
//! command an adapter of [`fuse()`]).

// Unit tests may unwrap: a failed unwrap there is a failed test.
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod coarse;
pub mod config;
pub mod error;
pub mod facade;
pub mod feature_tree;
pub mod features;
pub mod fuse;
pub mod icp;
pub mod node;
pub mod report;
pub mod surface;
pub mod transform;

pub use config::FuseConfig;
pub use error::{CloudRole, FuseError};
pub use fuse::{fuse, Fused, NoClock, Stopwatch, WallClock, FUSED_FROM};
pub use icp::Method;
pub use report::FuseReport;
