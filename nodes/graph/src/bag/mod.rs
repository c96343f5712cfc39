//! MCAP bags (profile `ros2`, `ros2msg` schemas, `cdr` messages), as rosbag2 writes them.

pub mod read;
pub mod write;

pub use read::{info, scan_file, BagError, BagInfo, BagMessage, Damage, TopicInfo};
pub use write::{BagCompression, BagOptions, BagWriteError, BagWriter};
