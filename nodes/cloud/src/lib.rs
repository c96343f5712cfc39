//! tjy_cloud: the point-cloud core shared by the nodes.
//!
//! - [`cloud`]: the columnar in-memory [`Cloud`] (f64 positions, typed attribute columns,
//!   named extras) and the project's class labels;
//! - [`io`]: reading LAS/LAZ, PCD, PLY, KITTI/nuScenes `.bin`, SemanticKITTI `.label` and
//!   `.npy`; writing PLY, PCD and LAS/LAZ; one [`IoError`] naming file and offset;
//! - [`convert`]: [`Cloud`] ↔ `sensor_msgs/PointCloud2`.
//!
//! No middleware here: nodes and the `tjy` command are the adapters.

// Unit tests may unwrap: a failed unwrap there is a failed test.
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod cloud;
pub mod convert;
pub mod io;

pub use cloud::{label, Cloud, CloudError, Extra, Organised, Scalar};
pub use convert::{from_pointcloud2, to_pointcloud2, XyzType};
pub use io::{read, read_with, write, Encoding, Format, IoError, ReadOptions};
