//! [`GeomError`]: the one error type of the geometry modules ([`crate::voxel`],
//! [`crate::normals`], [`crate::fpfh`], [`crate::cluster`], [`crate::filter`]).
//!
//! Geometry fails only on bad parameters (they come from launch files, so they are checked
//! rather than unwrapped) or on inputs of mismatched lengths; bad *points* (NaN, ±inf) are
//! never an error: each module documents what it does with them.

/// Why a geometry call refused its input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeomError {
    /// A length, radius, tolerance or threshold is out of its domain (`expected` says what
    /// the domain is, e.g. "finite and > 0").
    #[error("parameter {name} = {value} must be {expected}")]
    InvalidParameter { name: &'static str, value: f64, expected: &'static str },
    /// A point's voxel coordinate `coordinate / leaf_m` does not fit in an `i64`.
    #[error("voxel index of coordinate {coordinate} with leaf {leaf_m} m overflows i64")]
    VoxelIndexOverflow { coordinate: f64, leaf_m: f64 },
    /// Two per-point inputs that must have one entry per point do not.
    #[error("{what} has {actual} entries for {points} points")]
    LengthMismatch { what: &'static str, points: usize, actual: usize },
}

impl GeomError {
    /// `Ok(())` when `value` is finite and strictly positive.
    pub(crate) fn check_positive(name: &'static str, value: f64) -> Result<(), GeomError> {
        if value.is_finite() && value > 0.0 {
            Ok(())
        } else {
            Err(GeomError::InvalidParameter { name, value, expected: "finite and > 0" })
        }
    }

    /// `Ok(())` when `actual == points`.
    pub(crate) fn check_len(what: &'static str, points: usize, actual: usize) -> Result<(), GeomError> {
        if actual == points {
            Ok(())
        } else {
            Err(GeomError::LengthMismatch { what, points, actual })
        }
    }
}
