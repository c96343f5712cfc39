//! Standard ROS 2 (Jazzy) message types, field for field, and the project's own types.

pub mod builtin_interfaces;
pub mod geometry_msgs;
pub mod nav_msgs;
pub mod rosgraph_msgs;
pub mod sensor_msgs;
pub mod shape_msgs;
pub mod std_msgs;
pub mod tf2_msgs;
pub mod tjy_msgs;
pub mod visualization_msgs;
