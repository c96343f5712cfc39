//! The project's own message types.

use super::geometry_msgs::{Point, Transform};
use super::std_msgs::Header;
use crate::message::{MsgDescriptor, RosMessage};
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

ros_message! {
    /// A triangle mesh of one class (the reconstructor's `/recon/mesh/*`): vertex `i` is at
    /// `origin + positions[3i..3i + 3]` (float32 offsets from a float64 origin keep
    /// millimetres over kilometres of georeferenced map), with a unit normal and an RGBA
    /// colour per vertex, and triangles as index triples (counter-clockwise seen from
    /// outside / above). Every array is flat, so a large mesh encodes and decodes as a few
    /// block copies, like PointCloud2's `data`. See [`LabeledMesh::check`] for the layout
    /// rules; subscribers drop (and count) meshes that break them.
    "tjy_msgs"::LabeledMesh;
    manual_impl;
    {
        header: Header, name: String, label: u8, origin: [f64; 3], positions: Vec<f32>, normals: Vec<f32>,
        colors: Vec<u8>, indices: Vec<u32>
    }
}

impl RosMessage for LabeledMesh {
    const DESCRIPTOR: &'static MsgDescriptor = ros_message!(@descriptor "tjy_msgs"::LabeledMesh;
        [Header];
        "# frame_id: the frame of the vertices (e.g. map)\nstd_msgs/Header header\n# what it is: road, markings, buildings, vegetation, poles\nstring name\n# the class of every triangle (0 road_marking, 1 road_surface, 2 green_belt, 3 car, 4 traffic_pole, 5 tree, 6 building; 255 mixed)\nuint8 label\n# vertex i = origin + (positions[3i], positions[3i+1], positions[3i+2]) (m)\nfloat64[3] origin\nfloat32[] positions\n# unit normal per vertex, flat nx ny nz (empty: none)\nfloat32[] normals\n# colour per vertex, flat r g b a (empty: none)\nuint8[] colors\n# triangles, flat i j k, counter-clockwise seen from outside / above\nuint32[] indices\n");

    fn encoded_size_hint(&self) -> usize {
        96 + self.header.frame_id.len()
            + self.name.len()
            + 4 * (self.positions.len() + self.normals.len() + self.indices.len())
            + self.colors.len()
    }

    fn validate_message(&self) -> Result<(), String> {
        self.check()
    }
}

impl LabeledMesh {
    pub fn vertex_count(&self) -> usize {
        self.positions.len() / 3
    }

    pub fn triangle_count(&self) -> usize {
        self.indices.len() / 3
    }

    /// Vertex `i` in the header's frame (origin added).
    pub fn vertex(&self, i: usize) -> [f64; 3] {
        std::array::from_fn(|k| self.origin[k] + f64::from(self.positions[3 * i + k]))
    }

    /// The layout rules: `positions` and `indices` hold whole triples, `normals` is empty
    /// or one triple per vertex, `colors` empty or four bytes per vertex, every index names
    /// a vertex, and the origin is finite.
    ///
    /// # Errors
    /// The first rule broken, in words.
    pub fn check(&self) -> Result<(), String> {
        let n = self.vertex_count();
        if !self.positions.len().is_multiple_of(3) {
            return Err(format!("positions has {} values, not a multiple of 3", self.positions.len()));
        }
        if !self.normals.is_empty() && self.normals.len() != self.positions.len() {
            return Err(format!("normals has {} values for {n} vertices (want 0 or {})", self.normals.len(), 3 * n));
        }
        if !self.colors.is_empty() && self.colors.len() != 4 * n {
            return Err(format!("colors has {} bytes for {n} vertices (want 0 or {})", self.colors.len(), 4 * n));
        }
        if !self.indices.len().is_multiple_of(3) {
            return Err(format!("indices has {} values, not a multiple of 3", self.indices.len()));
        }
        if let Some(i) = self.indices.iter().find(|&&i| i as usize >= n) {
            return Err(format!("index {i} names no vertex ({n} vertices)"));
        }
        if !self.origin.iter().all(|c| c.is_finite()) {
            return Err(format!("origin {:?} is not finite", self.origin));
        }
        Ok(())
    }
}

ros_message! {
    /// One object of the reconstructed scene (a plant, a pole, a building) as the
    /// reconstructor's `assets.json` lists it: the class it came from, its type, the box of
    /// its points, where its template stands, and which template replaces it. (`label` and
    /// `kind` are `assets.json`'s `class` and `type`: both are keywords in Rust, and `class`
    /// in Python, which ROS 2's generated code would need as field names.)
    "tjy_msgs"::Asset;
    deps [Point];
    text "# position in the table (0, 1, ...)\nuint32 id\n# the class label the object came from (5 tree, 4 traffic_pole, 6 building)\nuint8 label\n# tree/conifer, tree/broadleaf, tree/ornamental, shrub, pole/lamp, pole/sign, pole/signal, building\nstring kind\n# axis-aligned box of the object's points (m, the array's frame)\ngeometry_msgs/Point min\ngeometry_msgs/Point max\n# centre of the box's bottom face: where the template stands\ngeometry_msgs/Point bottom_center\n# the template that replaces it (broadleaf_m, pole_lamp, extrusion_rect, ...)\nstring template\n";
    { id: u32, label: u8, kind: String, min: Point, max: Point, bottom_center: Point, template: String }
}

ros_message! {
    /// The reconstructor's asset table (`/recon/assets`).
    "tjy_msgs"::AssetArray;
    deps [Header, Asset];
    text "# frame_id: the frame of every asset's coordinates (e.g. map)\nstd_msgs/Header header\ntjy_msgs/Asset[] assets\n";
    { header: Header, assets: Vec<Asset> }
}

ros_message! {
    /// One lane: its centerline as a polyline in driving order, and the lanes it leads to.
    "tjy_msgs"::Lane;
    deps [Point];
    text "uint32 id\n# the centerline in driving order (m, the array's frame)\ngeometry_msgs/Point[] points\n# ids of the lanes this one leads into\nuint32[] successors\n";
    { id: u32, points: Vec<Point>, successors: Vec<u32> }
}

ros_message! {
    /// The lane graph (`/recon/lanes`).
    "tjy_msgs"::LaneArray;
    deps [Header, Lane];
    text "# frame_id: the frame of every lane's points (e.g. map)\nstd_msgs/Header header\ntjy_msgs/Lane[] lanes\n";
    { header: Header, lanes: Vec<Lane> }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::types::builtin_interfaces::Time;

    fn header() -> Header {
        Header { stamp: Time { sec: 12, nanosec: 345 }, frame_id: "map".into() }
    }

    fn mesh(n: usize) -> LabeledMesh {
        LabeledMesh {
            header: header(),
            name: "road".into(),
            label: 1,
            origin: [652_400.25, 3_390_100.5, 21.0],
            positions: (0..3 * n).map(|i| i as f32 * 0.25 - 7.0).collect(),
            normals: (0..3 * n).map(|i| if i % 3 == 2 { 1.0 } else { 0.0 }).collect(),
            colors: (0..4 * n).map(|i| (i % 251) as u8).collect(),
            indices: (0..n.saturating_sub(2)).flat_map(|i| [i as u32, i as u32 + 1, i as u32 + 2]).collect(),
        }
    }

    #[test]
    fn labeled_mesh_round_trips_and_encodes_its_arrays_as_blocks() {
        let m = mesh(1000);
        m.check().unwrap();
        let b = m.to_cdr();
        assert_eq!(LabeledMesh::from_cdr(&b).unwrap(), m);
        // Header (8 + "map"), name, label, padding, the origin, then four counted arrays:
        // nothing per element beyond its own bytes.
        let payload = 4 * (m.positions.len() + m.normals.len() + m.indices.len()) + m.colors.len();
        assert!(b.len() >= payload && b.len() <= payload + 96, "{} bytes for {payload}", b.len());
        assert!(b.len() <= m.encoded_size_hint());
        assert_eq!(m.vertex(1), [652_400.25 - 6.25, 3_390_100.5 - 6.0, 21.0 - 5.75]);
        let empty = LabeledMesh::default();
        empty.check().unwrap();
        assert_eq!(LabeledMesh::from_cdr(&empty.to_cdr()).unwrap(), empty);
    }

    #[test]
    fn labeled_mesh_layout_errors_are_named() {
        let bad = |f: fn(&mut LabeledMesh)| {
            let mut m = mesh(10);
            f(&mut m);
            m.validate_message().unwrap_err()
        };
        assert!(bad(|m| {
            m.positions.pop();
        })
        .contains("positions"));
        assert!(bad(|m| {
            m.normals.truncate(3);
        })
        .contains("normals"));
        assert!(bad(|m| {
            m.colors.push(0);
        })
        .contains("colors"));
        assert!(bad(|m| {
            m.indices.pop();
        })
        .contains("multiple of 3"));
        assert!(bad(|m| m.indices[4] = 10).contains("index 10"));
        assert!(bad(|m| m.origin[0] = f64::NAN).contains("origin"));
        let mut m = mesh(10);
        m.normals.clear();
        m.colors.clear();
        m.check().unwrap();
    }

    #[test]
    fn assets_and_lanes_round_trip() {
        let p = |x: f64, y: f64, z: f64| Point { x, y, z };
        let a = AssetArray {
            header: header(),
            assets: vec![
                Asset {
                    id: 0,
                    label: 5,
                    kind: "tree/broadleaf".into(),
                    min: p(1.0, 2.0, 0.0),
                    max: p(5.0, 6.0, 9.5),
                    bottom_center: p(3.0, 4.0, 0.0),
                    template: "broadleaf_m".into(),
                },
                Asset {
                    id: 1,
                    label: 6,
                    kind: "building".into(),
                    template: "extrusion_rect".into(),
                    ..Asset::default()
                },
            ],
        };
        assert_eq!(AssetArray::from_cdr(&a.to_cdr()).unwrap(), a);
        let l = LaneArray {
            header: header(),
            lanes: vec![
                Lane { id: 7, points: vec![p(0.0, 0.0, 0.0), p(10.0, 0.5, 0.1)], successors: vec![8, 9] },
                Lane::default(),
            ],
        };
        assert_eq!(LaneArray::from_cdr(&l.to_cdr()).unwrap(), l);
        assert_eq!(AssetArray::DESCRIPTOR.dds_name(), "tjy_msgs::msg::dds_::AssetArray_");
    }

    #[test]
    fn schemas_carry_their_dependencies() {
        let sections = |d: &MsgDescriptor| -> Vec<String> {
            d.schema_text().lines().filter(|l| l.starts_with("MSG: ")).map(str::to_string).collect()
        };
        assert_eq!(sections(LabeledMesh::DESCRIPTOR), ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]);
        assert_eq!(
            sections(AssetArray::DESCRIPTOR),
            ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time", "MSG: tjy_msgs/Asset", "MSG: geometry_msgs/Point"]
        );
        assert_eq!(
            sections(LaneArray::DESCRIPTOR),
            ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time", "MSG: tjy_msgs/Lane", "MSG: geometry_msgs/Point"]
        );
        assert_eq!(LabeledMesh::DESCRIPTOR.ros_name(), "tjy_msgs/msg/LabeledMesh");
    }
}
