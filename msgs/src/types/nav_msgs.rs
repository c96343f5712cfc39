//! `nav_msgs`: odometry.

use super::geometry_msgs::{PoseWithCovariance, TwistWithCovariance};
use super::std_msgs::Header;
use crate::ros_message;

ros_message! {
    /// Pose in `header.frame_id`, twist in `child_frame_id`.
    "nav_msgs"::Odometry;
    deps [Header, PoseWithCovariance, TwistWithCovariance];
    text "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n";
    { header: Header, child_frame_id: String, pose: PoseWithCovariance, twist: TwistWithCovariance }
}
