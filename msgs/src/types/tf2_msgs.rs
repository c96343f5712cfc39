//! `tf2_msgs`: the message on `/tf` and `/tf_static`.

use super::geometry_msgs::TransformStamped;
use crate::ros_message;

ros_message! {
    "tf2_msgs"::TFMessage;
    deps [TransformStamped];
    text "geometry_msgs/TransformStamped[] transforms\n";
    { transforms: Vec<TransformStamped> }
}
