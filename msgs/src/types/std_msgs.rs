//! `std_msgs`: headers and colours.

use super::builtin_interfaces::Time;
use crate::ros_message;

ros_message! {
    /// Stamp and coordinate frame of the data in a message.
    "std_msgs"::Header;
    deps [Time];
    text "builtin_interfaces/Time stamp\nstring frame_id\n";
    { stamp: Time, frame_id: String }
}

ros_message! {
    "std_msgs"::ColorRGBA;
    deps [];
    text "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n";
    { r: f32, g: f32, b: f32, a: f32 }
}

impl Header {
    pub fn new(stamp_ns: i64, frame_id: impl Into<String>) -> Self {
        Self { stamp: Time::from_nanos(stamp_ns), frame_id: frame_id.into() }
    }
}
