//! `tjy_msgs`: the ROS 2 message types tjyroad speaks, field for field as ROS 2 Jazzy
//! defines them, with their CDR encoding (XCDR1, little-endian), DDS type names, `.msg`
//! texts for MCAP `ros2msg` schemas, typed zero-copy PointCloud2 views, and the
//! `#[repr(C)]` shared-memory twins used by the iceoryx2 transport.

pub mod cdr;
pub mod dynamic;
pub mod message;
pub mod pointcloud;
#[cfg(feature = "random")]
pub mod random;
pub mod registry;
pub mod ros1;
pub mod shm;
pub mod types;

pub use cdr::{Cdr, CdrError, CdrErrorKind};
pub use message::{MsgDescriptor, RosMessage};
pub use pointcloud::{CloudLayout, FieldIter, FieldValue, PointCloud2View, PointCloudError};
pub use types::builtin_interfaces::{Duration, Time};
pub use types::geometry_msgs::{
    Point, Pose, PoseStamped, PoseWithCovariance, Quaternion, Transform, TransformStamped, Twist, TwistWithCovariance,
    Vector3,
};
pub use types::nav_msgs::Odometry;
pub use types::rosgraph_msgs::Clock;
pub use types::sensor_msgs::{
    CameraInfo, CompressedImage, Image, Imu, LaserScan, NavSatFix, NavSatStatus, PointCloud2, PointField,
    RegionOfInterest,
};
pub use types::shape_msgs::{Mesh, MeshTriangle};
pub use types::std_msgs::{ColorRGBA, Header, StringMsg};
pub use types::tf2_msgs::TFMessage;
pub use types::tjy_msgs::{Asset, AssetArray, LabeledMesh, Lane, LaneArray, MessageChunk, RegistrationReport};
pub use types::visualization_msgs::{Marker, MarkerArray, MeshFile, UVCoordinate};
