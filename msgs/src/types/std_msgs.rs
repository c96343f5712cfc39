//! `std_msgs`: headers, colours and strings.

use super::builtin_interfaces::Time;
use crate::cdr::{Cdr, CdrError, CdrReader, CdrWriter};
use crate::message::{MsgDescriptor, RosMessage};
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

/// `std_msgs/String` (named `StringMsg` here so it does not shadow Rust's `String`; its
/// `Debug` says `String`, as the type's name): a line of text, e.g. a JSON report.
#[derive(Clone, PartialEq, Default)]
pub struct StringMsg {
    pub data: String,
}

impl std::fmt::Debug for StringMsg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("String").field("data", &self.data).finish()
    }
}

impl Cdr for StringMsg {
    const MIN_SIZE: usize = <String as Cdr>::MIN_SIZE;
    fn encode(&self, w: &mut CdrWriter) {
        self.data.encode(w);
    }
    fn decode(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self { data: String::decode(r).map_err(|e| e.in_field("data"))? })
    }
}

#[cfg(feature = "random")]
impl crate::random::Random for StringMsg {
    fn random(rng: &mut crate::random::Rng) -> Self {
        Self { data: crate::random::Random::random(rng) }
    }
}

impl RosMessage for StringMsg {
    const DESCRIPTOR: &'static MsgDescriptor =
        &MsgDescriptor { package: "std_msgs", name: "String", text: "string data\n", deps: &[] };

    fn encoded_size_hint(&self) -> usize {
        16 + self.data.len()
    }
}

impl Header {
    pub fn new(stamp_ns: i64, frame_id: impl Into<String>) -> Self {
        Self { stamp: Time::from_nanos(stamp_ns), frame_id: frame_id.into() }
    }
}
