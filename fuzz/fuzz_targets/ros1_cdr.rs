//! Fuzz the ROS 1 → CDR transcoder (`tjy_msgs::ros1`, what `tjy bag convert` runs on
//! every message): the first byte picks a definition, the rest is the ROS 1 message.
//! Never a panic or an allocation past what the input can hold; and whenever it
//! transcodes, the CDR decodes along the ROS 2 text it wrote (the two walks agree).
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;
use tjy_msgs::dynamic::Schema;
use tjy_msgs::ros1::Ros1Type;
use tjy_msgs::RosMessage;

const SEP: &str = "================================================================================\n";

fn definitions() -> &'static [(Ros1Type, Schema)] {
    static DEFS: OnceLock<Vec<(Ros1Type, Schema)>> = OnceLock::new();
    DEFS.get_or_init(|| {
        let header = format!("{SEP}MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n");
        let texts = [
            (
                "test_pkg/All",
                format!(
                    "Header header\nbyte b\nchar c\nbool flag\nint16 i\nuint64 u\nfloat32 f\nfloat64 d\ntime t\n\
                     duration dur\nstring s\nfloat64[3] fixed\nuint8[] data\nstring[] names\nInner[] inners\n\
                     Inner[2] pair\nEmpty nothing\nint32[] ints\n{header}{SEP}MSG: test_pkg/Inner\nuint8 tag\n\
                     float64 value\nstring label\n{SEP}MSG: test_pkg/Empty\n"
                ),
            ),
            (
                "sensor_msgs/PointCloud2",
                format!(
                    "Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\n\
                     uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n{header}{SEP}\
                     MSG: sensor_msgs/PointField\nuint8 INT8=1\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n"
                ),
            ),
            // ROS 1's Marker: tjy's ROS 2 Marker has more fields, so it is migrated.
            (
                "visualization_msgs/Marker",
                format!(
                    "uint8 ARROW=0\nHeader header\nstring ns\nint32 id\nint32 type\nint32 action\n\
                     geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\n\
                     duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\n\
                     std_msgs/ColorRGBA[] colors\nstring text\nstring mesh_resource\n\
                     bool mesh_use_embedded_materials\n{header}{SEP}MSG: geometry_msgs/Pose\nPoint position\n\
                     Quaternion orientation\n{SEP}MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n\
                     {SEP}MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n\
                     {SEP}MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n\
                     {SEP}MSG: std_msgs/ColorRGBA\nfloat32 r\nfloat32 g\nfloat32 b\nfloat32 a\n"
                ),
            ),
            ("test_pkg/Deep", format!("Deep2[] a\n{SEP}MSG: test_pkg/Deep2\nDeep3[] b\nfloat64 x\n{SEP}MSG: test_pkg/Deep3\nstring[] c\nint8 y\n")),
        ];
        texts
            .iter()
            .map(|(name, text)| {
                let t = Ros1Type::new(name, text).expect("definition");
                let s = Schema::parse(t.ros2_name(), t.ros2_text()).expect("ros2 text");
                (t, s)
            })
            .collect()
    })
}

fuzz_target!(|data: &[u8]| {
    let Some((&pick, msg)) = data.split_first() else { return };
    let defs = definitions();
    let (t, ros2) = &defs[pick as usize % defs.len()];
    if let Ok(cdr) = t.to_cdr(msg) {
        if pick as usize % defs.len() == 2 {
            // The migrated Marker decodes as tjy's own type.
            assert!(tjy_msgs::Marker::from_cdr(&cdr).is_ok());
        }
        if let Err(e) = ros2.decode(&cdr) {
            // A ROS 1 string need not be UTF-8 (copied as it is); nothing else may fail.
            assert!(matches!(e.kind, tjy_msgs::CdrErrorKind::InvalidUtf8), "{e}");
        }
    }
});
