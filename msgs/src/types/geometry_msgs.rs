//! `geometry_msgs`: points, vectors, rotations, poses, transforms.

use super::std_msgs::Header;
use crate::ros_message;

ros_message! {
    "geometry_msgs"::Point;
    deps [];
    text "float64 x\nfloat64 y\nfloat64 z\n";
    { x: f64, y: f64, z: f64 }
}

ros_message! {
    "geometry_msgs"::Vector3;
    deps [];
    text "float64 x\nfloat64 y\nfloat64 z\n";
    { x: f64, y: f64, z: f64 }
}

ros_message! {
    /// A rotation. ROS defaults `w` to 1; `Default` here is all zeros (what a zeroed wire
    /// message decodes to), so use [`Quaternion::IDENTITY`] for "no rotation".
    "geometry_msgs"::Quaternion;
    deps [];
    text "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";
    { x: f64, y: f64, z: f64, w: f64 }
}

impl Quaternion {
    pub const IDENTITY: Self = Self { x: 0.0, y: 0.0, z: 0.0, w: 1.0 };
}

ros_message! {
    "geometry_msgs"::Pose;
    deps [Point, Quaternion];
    text "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n";
    { position: Point, orientation: Quaternion }
}

ros_message! {
    "geometry_msgs"::PoseStamped;
    deps [Header, Pose];
    text "std_msgs/Header header\ngeometry_msgs/Pose pose\n";
    { header: Header, pose: Pose }
}

ros_message! {
    "geometry_msgs"::PoseWithCovariance;
    deps [Pose];
    text "geometry_msgs/Pose pose\nfloat64[36] covariance\n";
    manual_default;
    { pose: Pose, covariance: [f64; 36] }
}

ros_message! {
    "geometry_msgs"::Twist;
    deps [Vector3];
    text "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n";
    { linear: Vector3, angular: Vector3 }
}

ros_message! {
    "geometry_msgs"::TwistWithCovariance;
    deps [Twist];
    text "geometry_msgs/Twist twist\nfloat64[36] covariance\n";
    manual_default;
    { twist: Twist, covariance: [f64; 36] }
}

ros_message! {
    "geometry_msgs"::Transform;
    deps [Vector3, Quaternion];
    text "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n";
    { translation: Vector3, rotation: Quaternion }
}

ros_message! {
    /// `parent_from_child`: maps points in `child_frame_id` into `header.frame_id`.
    "geometry_msgs"::TransformStamped;
    deps [Header, Transform];
    text "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n";
    { header: Header, child_frame_id: String, transform: Transform }
}

impl Default for PoseWithCovariance {
    fn default() -> Self {
        Self { pose: Pose::default(), covariance: [0.0; 36] }
    }
}

impl Default for TwistWithCovariance {
    fn default() -> Self {
        Self { twist: Twist::default(), covariance: [0.0; 36] }
    }
}
