//! `tjy_reconstructor`: lightweight road models from a labelled cloud (paper §5).
//!
//! - [`mesh`]: the triangle mesh type and the OBJ/MTL writer;
//! - [`surface`]: the road surface (height-field screened Poisson, quadtree simplification);
//! - [`distance`]: MeshLab-style distance from a reference mesh;
//! - [`error`]: [`ReconError`].

// Unit tests may unwrap: a failed unwrap there is a failed test.
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod assets;
pub mod distance;
pub mod error;
pub mod mesh;
pub mod surface;

pub use error::{ReconError, Result};
pub use mesh::Mesh;
