//! The project's own message types.

use super::geometry_msgs::Transform;
use super::std_msgs::Header;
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

ros_message! {
    /// What a registration found (the fuser's `/fuser/report`): the transform of the source
    /// frame into the target frame (`p_target = transform · p_source`), how well it fits,
    /// and the whole report as JSON (`tjy_fuser::FuseReport`, the `tjy fuse` command's
    /// `R.json`).
    "tjy_msgs"::RegistrationReport;
    deps [Header, Transform];
    text "# frame_id: the target frame (e.g. map)\nstd_msgs/Header header\n# the source frame (e.g. uav_map)\nstring child_frame_id\n# p_target = transform * p_source\ngeometry_msgs/Transform transform\n# the registration is not to be trusted (no overlap, one plane, a symmetric scene)\nbool degenerate\nstring reason\n# fraction of source points paired, and RMSE (m) per iteration, of the all-class fine step\nfloat64 fitness\nfloat64 rmse_m\nfloat64[] curve_m\nstring report_json\n";
    {
        header: Header, child_frame_id: String, transform: Transform, degenerate: bool, reason: String,
        fitness: f64, rmse_m: f64, curve_m: Vec<f64>, report_json: String
    }
}
