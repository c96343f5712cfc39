//! [`FuseError`]: why registration refused its input.
//!
//! Errors are for inputs that cannot be registered at all (too few usable points, bad
//! parameters, a malformed initial transform). Inputs that can be processed but whose
//! result cannot be trusted (one plane, no overlap, a near-symmetric scene) are not errors:
//! the report says `degenerate: true` with the reason, so the caller still sees what was
//! tried ([`crate::FuseReport`]).

use std::fmt;

use tjy_cloud::GeomError;

/// Which input a message is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloudRole {
    /// The cloud that is moved (the image cloud).
    Source,
    /// The fixed cloud (the laser cloud).
    Target,
}

impl fmt::Display for CloudRole {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            CloudRole::Source => "source",
            CloudRole::Target => "target",
        })
    }
}

/// Why a registration call refused its input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FuseError {
    /// A cloud has fewer finite points (after dropping NaN / infinite ones) than the step
    /// needs (`needed`).
    #[error("the {cloud} cloud has {points} finite points; {step} needs at least {needed}")]
    TooFewPoints { cloud: CloudRole, step: &'static str, points: usize, needed: usize },
    /// A parameter is out of its domain (`expected` says what the domain is).
    #[error("parameter {name} = {value} must be {expected}")]
    InvalidParameter { name: &'static str, value: f64, expected: &'static str },
    /// An initial or prior transform is not rigid.
    #[error("not a rigid transform: {reason}")]
    InvalidTransform { reason: &'static str },
    /// A per-point column has the wrong length.
    #[error("{what} has {actual} entries for {points} points")]
    LengthMismatch { what: &'static str, points: usize, actual: usize },
    /// A cloud's columns disagree with its point count.
    #[error("the {cloud} cloud is malformed: {error}")]
    MalformedCloud { cloud: CloudRole, error: tjy_cloud::CloudError },
    /// The point-cloud core refused a derived parameter (e.g. a voxel leaf too small for
    /// the coordinates).
    #[error(transparent)]
    Geom(#[from] GeomError),
}

impl FuseError {
    /// `Ok(())` when `value` is finite and strictly positive.
    pub(crate) fn check_positive(name: &'static str, value: f64) -> Result<(), FuseError> {
        if value.is_finite() && value > 0.0 {
            Ok(())
        } else {
            Err(FuseError::InvalidParameter { name, value, expected: "finite and > 0" })
        }
    }

    /// `Ok(())` when `value` is in `[lo, hi]`.
    pub(crate) fn check_range(
        name: &'static str,
        value: f64,
        lo: f64,
        hi: f64,
        expected: &'static str,
    ) -> Result<(), FuseError> {
        if (lo..=hi).contains(&value) {
            Ok(())
        } else {
            Err(FuseError::InvalidParameter { name, value, expected })
        }
    }
}
