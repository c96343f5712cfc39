//! The reconstructor's one error type.

use std::path::PathBuf;

/// Why a reconstruction step failed.
#[derive(Debug, thiserror::Error)]
pub enum ReconError {
    #[error("{what}: {reason}")]
    Input { what: String, reason: String },
    #[error("parameter {name} = {value}: {reason}")]
    Param { name: &'static str, value: String, reason: String },
    #[error("geometry: {0}")]
    Geom(#[from] tjy_cloud::GeomError),
    #[error("writing {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("reading {path}: {reason}")]
    Read { path: PathBuf, reason: String },
}

impl ReconError {
    pub fn input(what: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Input { what: what.into(), reason: reason.into() }
    }

    pub fn param(name: &'static str, value: impl ToString, reason: impl Into<String>) -> Self {
        Self::Param { name, value: value.to_string(), reason: reason.into() }
    }
}

pub type Result<T, E = ReconError> = std::result::Result<T, E>;
