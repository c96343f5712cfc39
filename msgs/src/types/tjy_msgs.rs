//! The project's own message types.

use crate::ros_message;

ros_message! {
    /// One piece of a large message that the DDS transport sends in pieces (each small
    /// enough to travel as one unfragmented RTPS DATA submessage); subscribers put the
    /// pieces of `message_id` back together by `index`.
    "tjy_msgs"::MessageChunk;
    deps [];
    text "uint64 message_id\nuint32 index\nuint32 count\nuint64 total_bytes\nuint8[] data\n";
    { message_id: u64, index: u32, count: u32, total_bytes: u64, data: Vec<u8> }
}
