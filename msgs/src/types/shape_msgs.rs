//! `shape_msgs`: triangle meshes.

use super::geometry_msgs::Point;
use crate::ros_message;

ros_message! {
    "shape_msgs"::MeshTriangle;
    deps [];
    text "uint32[3] vertex_indices\n";
    { vertex_indices: [u32; 3] }
}

ros_message! {
    "shape_msgs"::Mesh;
    deps [MeshTriangle, Point];
    text "shape_msgs/MeshTriangle[] triangles\ngeometry_msgs/Point[] vertices\n";
    { triangles: Vec<MeshTriangle>, vertices: Vec<Point> }
}
