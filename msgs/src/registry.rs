//! A run-time table of every message type, for tools that pick a type by name (echo,
//! bag readers, fidelity tests).

use crate::cdr::CdrError;
use crate::message::{MsgDescriptor, RosMessage};
use crate::*;

/// Type-erased operations on one message type.
#[derive(Debug)]
pub struct TypeEntry {
    pub descriptor: &'static MsgDescriptor,
    /// Decode a CDR buffer (with header) and encode it again.
    pub reencode: fn(&[u8]) -> Result<Vec<u8>, CdrError>,
    /// Decode and pretty-print with `{:?}`.
    pub debug: fn(&[u8]) -> Result<String, CdrError>,
    /// A seeded random message, CDR-encoded with header.
    #[cfg(feature = "random")]
    pub random_cdr: fn(&mut crate::random::Rng) -> Vec<u8>,
}

fn reencode<T: RosMessage>(b: &[u8]) -> Result<Vec<u8>, CdrError> {
    T::from_cdr(b).map(|m| m.to_cdr())
}

fn debug<T: RosMessage>(b: &[u8]) -> Result<String, CdrError> {
    T::from_cdr(b).map(|m| format!("{m:?}"))
}

#[cfg(feature = "random")]
fn random_cdr<T: RosMessage + crate::random::Random>(rng: &mut crate::random::Rng) -> Vec<u8> {
    T::random(rng).to_cdr()
}

macro_rules! entries {
    ($($t:ty),* $(,)?) => {
        &[$(TypeEntry {
            descriptor: <$t as RosMessage>::DESCRIPTOR,
            reencode: reencode::<$t>,
            debug: debug::<$t>,
            #[cfg(feature = "random")]
            random_cdr: random_cdr::<$t>,
        }),*]
    };
}

static ALL: &[TypeEntry] = entries![
    Time,
    Duration,
    Header,
    ColorRGBA,
    StringMsg,
    Point,
    Vector3,
    Quaternion,
    Pose,
    PoseStamped,
    PoseWithCovariance,
    Twist,
    TwistWithCovariance,
    Transform,
    TransformStamped,
    PointField,
    PointCloud2,
    LaserScan,
    Image,
    CompressedImage,
    RegionOfInterest,
    CameraInfo,
    NavSatStatus,
    NavSatFix,
    Imu,
    Odometry,
    TFMessage,
    MeshTriangle,
    Mesh,
    UVCoordinate,
    MeshFile,
    Marker,
    MarkerArray,
    Clock,
    MessageChunk,
    RegistrationReport,
    LabeledMesh,
    Asset,
    AssetArray,
    Lane,
    LaneArray,
];

/// Every type this crate defines.
pub fn all() -> &'static [TypeEntry] {
    ALL
}

/// Look a type up by `pkg/msg/Name`, `pkg/Name` or its DDS name.
pub fn by_name(name: &str) -> Option<&'static TypeEntry> {
    ALL.iter().find(|e| {
        let d = e.descriptor;
        d.ros_name() == name || d.short_name() == name || d.dds_name() == name
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_ros_and_dds_conventions() {
        let d = PointCloud2::DESCRIPTOR;
        assert_eq!(d.ros_name(), "sensor_msgs/msg/PointCloud2");
        assert_eq!(d.dds_name(), "sensor_msgs::msg::dds_::PointCloud2_");
        assert!(by_name("sensor_msgs/PointCloud2").is_some());
        assert!(by_name("geometry_msgs::msg::dds_::Pose_").is_some());
    }

    #[test]
    fn schema_lists_each_dependency_once_depth_first() {
        let s = PointCloud2::DESCRIPTOR.schema_text();
        let msgs: Vec<&str> = s.lines().filter(|l| l.starts_with("MSG: ")).collect();
        assert_eq!(msgs, ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time", "MSG: sensor_msgs/PointField"]);
        assert!(s.starts_with("std_msgs/Header header\n"));
    }
}
