//! `visualization_msgs`: markers (as Jazzy defines them, with textures and mesh files).

use super::builtin_interfaces::Duration;
use super::geometry_msgs::{Point, Pose, Vector3};
use super::sensor_msgs::CompressedImage;
use super::std_msgs::{ColorRGBA, Header};
use crate::ros_message;

ros_message! {
    "visualization_msgs"::UVCoordinate;
    deps [];
    text "float32 u\nfloat32 v\n";
    { u: f32, v: f32 }
}

ros_message! {
    "visualization_msgs"::MeshFile;
    deps [];
    text "string filename\nuint8[] data\n";
    { filename: String, data: Vec<u8> }
}

ros_message! {
    "visualization_msgs"::Marker;
    deps [Header, Pose, Vector3, ColorRGBA, Duration, Point, CompressedImage, UVCoordinate, MeshFile];
    text "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\nint32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\nint32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\nint32 ARROW_STRIP=12\nint32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\nstd_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring texture_resource\nsensor_msgs/CompressedImage texture\nvisualization_msgs/UVCoordinate[] uv_coordinates\nstring text\nstring mesh_resource\nvisualization_msgs/MeshFile mesh_file\nbool mesh_use_embedded_materials\n";
    {
        header: Header, ns: String, id: i32,
        /// Marker shape (`type` in the `.msg`).
        marker_type: i32,
        action: i32, pose: Pose, scale: Vector3, color: ColorRGBA,
        lifetime: Duration, frame_locked: bool, points: Vec<Point>, colors: Vec<ColorRGBA>,
        texture_resource: String, texture: CompressedImage, uv_coordinates: Vec<UVCoordinate>,
        text: String, mesh_resource: String, mesh_file: MeshFile, mesh_use_embedded_materials: bool,
    }
}

ros_message! {
    "visualization_msgs"::MarkerArray;
    deps [Marker];
    text "visualization_msgs/Marker[] markers\n";
    { markers: Vec<Marker> }
}
