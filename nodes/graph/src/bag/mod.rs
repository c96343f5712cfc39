//! MCAP bags (profile `ros2`, `ros2msg` schemas, `cdr` messages), as rosbag2 writes them.

mod direct;
pub mod from_ros1;
pub mod read;
pub mod ros1;
pub mod write;

pub use read::{
    cloud_parts, info, scan_file, BagError, BagInfo, BagMessage, BagReader, BagStream, Damage, FileStream,
    MessageBytes, StreamMessage, TopicInfo,
};
pub use write::{BagCompression, BagOptions, BagWriteError, BagWriter};
