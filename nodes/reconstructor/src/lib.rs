//! `tjy_reconstructor`: lightweight road models from a labelled cloud (paper §5).
//!
//! - [`mesh`]: the triangle mesh type and the OBJ/MTL writer;
//! - [`surface`]: the road surface (height-field screened Poisson, quadtree simplification);
//! - [`distance`]: MeshLab-style distance from a reference mesh;
//! - [`markings`]: marking meshes draped on the road;
//! - [`lanes`]: lane centerlines (road segments, marking lines, lanes between them);
//! - [`assets`]: plants, poles and buildings as assets;
//! - [`gltf`]: the GLB writer;
//! - [`reconstruct()`]: the whole scene and its output folder;
//! - [`node`]: the `reconstructor` node (labelled cloud tiles in, meshes, assets, lanes and
//!   a report out);
//! - [`error`]: [`ReconError`].

// Unit tests may unwrap: a failed unwrap there is a failed test.
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod assets;
pub mod distance;
pub mod error;
pub mod gltf;
pub mod lane_score;
pub mod lanes;
pub mod marking_score;
pub mod markings;
pub mod mesh;
pub mod node;
pub mod reconstruct;
pub mod surface;

pub use error::{ReconError, Result};
pub use mesh::Mesh;
pub use reconstruct::{reconstruct, ReconConfig, Reconstruction};
