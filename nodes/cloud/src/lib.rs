//! tjy_cloud: the point-cloud core shared by the nodes.
//!
//! - [`cloud`]: the columnar in-memory [`Cloud`] (f64 positions, typed attribute columns,
//!   named extras) and the project's class labels;
//! - [`io`]: reading LAS/LAZ, PCD, PLY, KITTI/nuScenes `.bin`, SemanticKITTI `.label` and
//!   `.npy`; writing PLY, PCD and LAS/LAZ; one [`IoError`] naming file and offset;
//! - [`convert`]: [`Cloud`] ↔ `sensor_msgs/PointCloud2`;
//! - geometry: [`kdtree`] (exact KNN/radius search, [`KdTree`]), [`grid`] (exact KNN with
//!   a large k over a small set, [`Grid`]), [`voxel`] (voxel-grid
//!   downsampling), [`normals`] (PCA normals and curvature), [`fpfh`] (FPFH descriptors),
//!   [`cluster`] (Euclidean clustering, region growing), [`filter`] (statistical outlier
//!   removal), all failing with one [`GeomError`]. Per-point work runs on rayon and every
//!   result is independent of the thread count.
//!
//! No middleware here: nodes and the `tjy` command are the adapters.

// Unit tests may unwrap: a failed unwrap there is a failed test.
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod cloud;
pub mod cluster;
pub mod convert;
pub mod filter;
pub mod fpfh;
pub mod geom_error;
pub mod grid;
pub mod io;
pub mod kdtree;
pub mod normals;
pub mod voxel;

pub use cloud::{label, Cloud, CloudError, Extra, Organised, Scalar};
pub use convert::{from_pointcloud2, to_pointcloud2, XyzType};
pub use geom_error::GeomError;
pub use grid::Grid;
pub use io::{read, read_with, write, Encoding, Format, IoError, ReadOptions};
pub use kdtree::{KdTree, KnnTable, Neighbour, RadiusTable};
