//! The `reconstructor` node: accumulates labelled cloud tiles (`/fused/cloud_labeled`,
//! PointCloud2 with `x y z` + `label`, optionally `fused_from`: 0 laser, 1 image), runs
//! [`crate::reconstruct()`] on everything received once the input is complete, optionally
//! writes the output folder ([`crate::Reconstruction::write`], param `out_dir`), and
//! publishes, all reliable + transient local (depth 1) so late subscribers get the latest
//! scene:
//! - `/recon/mesh/{road,markings,buildings,vegetation,poles}`: one `tjy_msgs/LabeledMesh`
//!   each (see [`to_labeled_mesh`]: float32 offsets from a float64 origin, per-vertex
//!   normals and sRGB class colours, the class label, `name` = the part). `road` is the
//!   plane-fitted level of detail that `scene.glb` holds (`road_full: true`: the accurate
//!   mesh of `road.obj`). A part with nothing in it is published as an empty mesh, so
//!   every topic says what the latest scene holds;
//! - `/recon/assets`: a `tjy_msgs/AssetArray`, the table `assets.json` holds (plants,
//!   poles, buildings: class, type, box, bottom centre, template);
//! - `/recon/lanes`: a `tjy_msgs/LaneArray`, the lane graph `centerlines.json` holds
//!   ([`crate::lanes`]: each lane's centerline in driving order and its successors);
//! - `/recon/report`: a `std_msgs/String` holding JSON: the library's report
//!   (`report.json`: points per class, road statistics, triangles, timings; `bytes` per
//!   file when `out_dir` is set) plus `input` (tiles, points, skipped and malformed
//!   counts so far, frame) and `node` (road mesh chosen, output folder, write error if any).
//!   Published last, so whoever receives it finds every other output latched.
//!
//! **When the input is complete.** Tiles stream in with no end-of-stream marker, so a
//! reconstruction starts once at least one tile is in and either `tiles` (when not 0)
//! tiles have arrived, or no tile has arrived for `idle_flush_s` wall seconds. It runs on
//! its own thread, so the node keeps draining its input (and answers a stop) meanwhile; at
//! a stop a reconstruction in progress is abandoned.
//!
//! **Tiles after a reconstruction.** The default input, the fuser, republishes its whole
//! fused cloud each time it fuses again, so by default (`keep_after_flush: false`) the
//! tiles that arrive after a reconstruction started make a new cloud that replaces the
//! old one. For an upstream that streams disjoint tiles for ever (a live drive),
//! `keep_after_flush: true` adds them to the earlier tiles and reconstructs everything
//! again. Either way the new outputs replace the old ones.
//!
//! A message that decodes but is not a usable labelled cloud (no x/y/z, no `label` field,
//! fields that overrun the point step, data shorter than the points need), or whose frame
//! differs from the first tile's, is counted, logged (first 5, then every 100th) and
//! skipped (it neither restarts the idle period nor triggers a reconstruction); so is a
//! tile that would take the cloud past `max_points`. A message the transport already
//! rejects (a PointCloud2 whose layout is inconsistent) is counted by the subscriber and
//! reported as `malformed`. A reconstruction that fails, or an output
//! folder that cannot be written, is logged and counted; the node keeps running.

use std::path::PathBuf;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;
use tjy_cloud::{from_pointcloud2, label, Cloud};
use tjy_graph::launch::{NodeKind, RunError, Stop};
use tjy_graph::{Node, Publisher, Qos, Subscriber};
use tjy_msgs::{AssetArray, Header, LabeledMesh, LaneArray, Point, PointCloud2, StringMsg, Time};

use crate::assets::Asset;
use crate::reconstruct::CLASS_COLOURS;
use crate::{reconstruct, Mesh, ReconConfig, Reconstruction};

fn s(v: &str) -> String {
    v.to_string()
}
fn cloud_topic() -> String {
    s("/fused/cloud_labeled")
}
fn mesh_topic() -> String {
    s("/recon/mesh")
}
fn assets_topic() -> String {
    s("/recon/assets")
}
fn lanes_topic() -> String {
    s("/recon/lanes")
}
fn report_topic() -> String {
    s("/recon/report")
}
fn map_frame() -> String {
    s("map")
}
fn idle() -> f64 {
    5.0
}
fn max_points() -> usize {
    100_000_000
}
fn linger() -> f64 {
    10.0
}

/// Params of the `reconstructor` node.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ReconstructorParams {
    /// Labelled cloud tiles in (PointCloud2 with `label`; `fused_from` when fused).
    #[serde(default = "cloud_topic")]
    pub cloud_topic: String,
    /// The meshes go to `<mesh_topic>/{road,markings,buildings,vegetation,poles}`.
    #[serde(default = "mesh_topic")]
    pub mesh_topic: String,
    #[serde(default = "assets_topic")]
    pub assets_topic: String,
    /// The lane graph (empty until centerlines are reconstructed).
    #[serde(default = "lanes_topic")]
    pub lanes_topic: String,
    /// The report, JSON in a std_msgs/String.
    #[serde(default = "report_topic")]
    pub report_topic: String,
    /// The outputs' frame when the tiles carry none (else the tiles' frame).
    #[serde(default = "map_frame")]
    pub frame: String,
    /// Reconstruct after this many wall seconds without a new tile (0, 600].
    #[serde(default = "idle")]
    pub idle_flush_s: f64,
    /// Reconstruct as soon as this many tiles have arrived; 0: unknown, wait for the idle
    /// period.
    #[serde(default)]
    pub tiles: usize,
    /// Most points kept (a memory guard); tiles beyond it are skipped.
    #[serde(default = "max_points")]
    pub max_points: usize,
    /// Tiles after a reconstruction are added to the earlier ones (an upstream streaming
    /// disjoint tiles); false: they start a new cloud (an upstream that republishes its
    /// whole cloud, as the fuser does).
    #[serde(default)]
    pub keep_after_flush: bool,
    /// Publish the accurate road mesh (`road.obj`) on `<mesh_topic>/road` instead of the
    /// level of detail (`scene.glb`'s).
    #[serde(default)]
    pub road_full: bool,
    /// Also write the output folder here (OBJ + MTL per part, scene.glb, assets.json,
    /// report.json; rewritten by each reconstruction); empty: write nothing.
    #[serde(default)]
    pub out_dir: String,
    /// Exit (cleanly) after this many reconstructions have been published, once their
    /// subscribers have them (DDS: acknowledged, waiting up to `exit_linger_s`); 0: run
    /// until stopped. With
    /// `on_exit: shutdown` in a launch file this ends a batch graph (the demo).
    #[serde(default)]
    pub exit_after: u64,
    #[serde(default = "linger")]
    pub exit_linger_s: f64,
    /// Subscribe to `cloud_topic` transient local (the input must then be offered so, as
    /// the fuser's latched output is): a respawned reconstructor gets the last fused cloud
    /// again and finishes the work its killed predecessor had begun.
    #[serde(default)]
    pub latched_input: bool,
    /// The reconstruction (`tjy_reconstructor::ReconConfig`; the `tjy reconstruct`
    /// command's config JSON).
    #[serde(default)]
    pub recon: ReconConfig,
}

/// The mesh parts in publishing order: topic suffix, class label.
pub const PARTS: [(&str, u8); 5] = [
    ("road", label::ROAD_SURFACE),
    ("markings", label::ROAD_MARKING),
    ("buildings", label::BUILDING),
    ("vegetation", label::TREE),
    ("poles", label::TRAFFIC_POLE),
];

/// Linear [0, 1] → 8-bit sRGB.
fn srgb8(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.003_130_8 { 12.92 * c } else { 1.055 * c.powf(1.0 / 2.4) - 0.055 };
    (s * 255.0).round() as u8
}

/// `mesh` as a `tjy_msgs/LabeledMesh`: vertices as float32 offsets from the centre of its
/// box rounded to whole metres (float64), area-weighted vertex normals, every vertex in the
/// class colour of `label` ([`CLASS_COLOURS`], sRGB 8-bit, alpha 255; grey for a label
/// without one).
pub fn to_labeled_mesh(mesh: &Mesh, name: &str, label: u8, header: Header) -> LabeledMesh {
    let origin = mesh.bounds().map_or([0.0; 3], |(lo, hi)| std::array::from_fn(|k| ((lo[k] + hi[k]) * 0.5).round()));
    let positions =
        mesh.vertices.iter().flat_map(|v| std::array::from_fn::<f32, 3, _>(|k| (v[k] - origin[k]) as f32)).collect();
    let normals = mesh.vertex_normals().into_iter().flatten().collect();
    let rgba = CLASS_COLOURS.get(label as usize).map_or([128, 128, 128, 255], |(_, c)| {
        [srgb8(c[0]), srgb8(c[1]), srgb8(c[2]), (c[3].clamp(0.0, 1.0) * 255.0).round() as u8]
    });
    let colors = std::iter::repeat_n(rgba, mesh.vertices.len()).flatten().collect();
    let indices = mesh.triangles.iter().flatten().copied().collect();
    LabeledMesh { header, name: name.to_string(), label, origin, positions, normals, colors, indices }
}

/// The geometry of a `LabeledMesh` back as a [`Mesh`] (vertices with the origin added).
pub fn from_labeled_mesh(m: &LabeledMesh) -> Mesh {
    Mesh {
        vertices: (0..m.vertex_count()).map(|i| m.vertex(i)).collect(),
        triangles: m.indices.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect(),
    }
}

fn point(p: &[f64; 3]) -> Point {
    Point { x: p[0], y: p[1], z: p[2] }
}

/// The asset table as a `tjy_msgs/AssetArray` (`class` → `label`, `type` → `kind`).
pub fn to_asset_array(assets: &[Asset], header: Header) -> AssetArray {
    AssetArray {
        header,
        assets: assets
            .iter()
            .map(|a| tjy_msgs::Asset {
                id: a.id,
                label: a.class,
                kind: a.kind.clone(),
                min: point(&a.min),
                max: point(&a.max),
                bottom_center: point(&a.bottom_center),
                template: a.template.clone(),
            })
            .collect(),
    }
}

/// The lane graph as a message (points in the input's frame).
pub fn to_lane_array(l: &crate::lanes::Lanes, header: Header) -> LaneArray {
    LaneArray {
        header,
        lanes: l
            .lanes
            .iter()
            .map(|lane| tjy_msgs::Lane {
                id: lane.id,
                points: lane.points.iter().map(point).collect(),
                successors: lane.successors.clone(),
            })
            .collect(),
    }
}

/// The accumulated tiles.
struct Input {
    topic: String,
    tiles: Vec<Cloud>,
    points: usize,
    frame: Option<String>,
    stamp: Time,
    /// Over the node's life.
    received: u64,
    skipped: u64,
}

impl Input {
    fn clear(&mut self) {
        self.tiles.clear();
        self.points = 0;
        self.frame = None;
        self.stamp = Time::default();
    }

    /// Adds `msg`, or says why it is skipped.
    fn push(&mut self, msg: &PointCloud2, max_points: usize) -> Result<(), String> {
        let cloud = from_pointcloud2(msg).map_err(|e| e.to_string())?;
        if cloud.label.is_none() {
            return Err("no 'label' field: segment the cloud first".into());
        }
        if let Some(f) = &self.frame {
            if *f != msg.header.frame_id {
                return Err(format!("frame '{}' differs from the first tile's '{f}'", msg.header.frame_id));
            }
        }
        if self.points + cloud.len() > max_points {
            return Err(format!("{} more points would pass max_points = {max_points}", cloud.len()));
        }
        self.frame = Some(msg.header.frame_id.clone());
        if msg.header.stamp.as_nanos() > self.stamp.as_nanos() {
            self.stamp = msg.header.stamp.clone();
        }
        self.points += cloud.len();
        self.tiles.push(cloud);
        Ok(())
    }
}

/// Adds `m` to `input`, or counts and logs why not; whether it was added.
fn accept(node: &Node, input: &mut Input, m: &PointCloud2, max_points: usize) -> bool {
    input.received += 1;
    match input.push(m, max_points) {
        Ok(()) => true,
        Err(e) => {
            input.skipped += 1;
            if input.skipped <= 5 || input.skipped.is_multiple_of(100) {
                tracing::warn!(parent: node.span(), topic = %input.topic, skipped = input.skipped, "unusable cloud skipped: {e}");
            }
            false
        }
    }
}

fn drain(sub: &mut Subscriber<PointCloud2>, max: usize, mut f: impl FnMut(&PointCloud2)) -> Result<usize, RunError> {
    let mut n = 0;
    while n < max {
        match sub.recv_timeout(Duration::ZERO)? {
            Some(m) => f(&m.into_owned()),
            None => break,
        }
        n += 1;
    }
    Ok(n)
}

/// The outputs of one reconstruction, ready to publish.
struct Outputs {
    meshes: Vec<LabeledMesh>,
    assets: AssetArray,
    lanes: LaneArray,
    report: StringMsg,
    write_error: Option<String>,
}

/// What a job knows of the input it was given.
struct JobInput {
    cloud: Cloud,
    header: Header,
    tiles: usize,
    skipped: u64,
    malformed: u64,
}

/// The messages of a reconstruction `r` (see the module docs), after writing `out_dir`.
fn outputs(r: &Reconstruction, input: &JobInput, p: &ReconstructorParams) -> Result<Outputs, String> {
    let mut write_error = None;
    let mut report = if p.out_dir.is_empty() {
        r.report.clone()
    } else {
        match r.write(&PathBuf::from(&p.out_dir)) {
            Ok(rep) => rep,
            Err(e) => {
                write_error = Some(e.to_string());
                r.report.clone()
            }
        }
    };
    report["input"] = json!({
        "tiles": input.tiles,
        "points": input.cloud.len(),
        "skipped": input.skipped,
        "malformed": input.malformed,
        "frame": input.header.frame_id,
    });
    report["node"] = json!({
        "road_mesh": if p.road_full { "full" } else { "lod" },
        "out_dir": (!p.out_dir.is_empty()).then_some(&p.out_dir),
        "write_error": write_error,
    });
    let empty = Mesh::default();
    let road = if p.road_full { r.road.as_ref().map_or(&empty, |s| &s.mesh) } else { &r.road_lod };
    let parts = [road, &r.markings.mesh, &r.buildings, &r.vegetation, &r.poles];
    let meshes = PARTS
        .iter()
        .zip(parts)
        .map(|(&(name, l), mesh)| to_labeled_mesh(mesh, name, l, input.header.clone()))
        .collect();
    Ok(Outputs {
        meshes,
        assets: to_asset_array(&r.assets, input.header.clone()),
        lanes: to_lane_array(&r.lanes, input.header.clone()),
        report: StringMsg { data: serde_json::to_string(&report).map_err(|e| format!("report: {e}"))? },
        write_error,
    })
}

type Job = JoinHandle<Result<Outputs, String>>;

struct Out {
    meshes: Vec<Publisher<LabeledMesh>>,
    assets: Publisher<AssetArray>,
    lanes: Publisher<LaneArray>,
    report: Publisher<StringMsg>,
}

fn check_params(p: &ReconstructorParams) -> Result<(), String> {
    if !(0.0..=60.0).contains(&p.exit_linger_s) {
        return Err(format!("exit_linger_s {} is out of range [0, 60]", p.exit_linger_s));
    }
    if !(p.idle_flush_s > 0.0 && p.idle_flush_s <= 600.0) {
        return Err(format!("idle_flush_s {} is out of range (0, 600]", p.idle_flush_s));
    }
    let r = &p.recon;
    for (name, v) in [("recon.lod_cell_m", r.lod_cell_m), ("recon.image_ground_cell_m", r.image_ground_cell_m)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(format!("{name} {v} must be finite and > 0"));
        }
    }
    r.surface.validate().map_err(|e| format!("recon.surface: {e}"))?;
    r.vegetation.validate().map_err(|e| format!("recon.vegetation: {e}"))?;
    r.poles.validate().map_err(|e| format!("recon.poles: {e}"))?;
    r.buildings.validate().map_err(|e| format!("recon.buildings: {e}"))?;
    Ok(())
}

fn run(node: &Node, stop: &Stop) -> Result<(), RunError> {
    let p: ReconstructorParams = node.config()?;
    let name = node.fully_qualified_name();
    check_params(&p).map_err(|e| format!("{name}: {e}"))?;
    let latched = Qos::transient_local(1);
    let prefix = p.mesh_topic.trim_end_matches('/');
    let out = Out {
        meshes: PARTS
            .iter()
            .map(|(part, _)| node.publisher::<LabeledMesh>(&format!("{prefix}/{part}"), latched))
            .collect::<Result<_, _>>()?,
        assets: node.publisher::<AssetArray>(&p.assets_topic, latched)?,
        lanes: node.publisher::<LaneArray>(&p.lanes_topic, latched)?,
        report: node.publisher::<StringMsg>(&p.report_topic, latched)?,
    };
    let in_qos = if p.latched_input { Qos::transient_local(16) } else { Qos::reliable(16) };
    let mut sub = node.subscriber::<PointCloud2>(&p.cloud_topic, in_qos)?;
    let mut input = Input {
        topic: p.cloud_topic.clone(),
        tiles: Vec::new(),
        points: 0,
        frame: None,
        stamp: Time::default(),
        received: 0,
        skipped: 0,
    };
    tracing::info!(parent: node.span(), input = %p.cloud_topic, meshes = %prefix, "reconstructing");
    let idle = Duration::from_secs_f64(p.idle_flush_s);
    let mut last_tile = Instant::now();
    let mut dirty = false;
    let mut job: Option<(Job, Instant, usize)> = None;
    let (mut runs, mut failures) = (0u64, 0u64);
    while !stop.is_stopped() {
        // Messages received, and tiles added (an unusable message does not restart the idle
        // period nor trigger another reconstruction).
        let mut added = 0;
        let n = drain(&mut sub, 64, |m| added += usize::from(accept(node, &mut input, m, p.max_points)))?;
        if added > 0 {
            last_tile = Instant::now();
            dirty = true;
        }
        if job.as_ref().is_some_and(|(h, _, _)| h.is_finished()) {
            if let Some((h, t0, tiles)) = job.take() {
                let secs = t0.elapsed().as_secs_f64();
                match h.join() {
                    Ok(Ok(o)) => {
                        if let Some(e) = &o.write_error {
                            failures += 1;
                            tracing::warn!(parent: node.span(), failures, "output folder not written (outputs published): {e}");
                        }
                        let triangles: usize = o.meshes.iter().map(LabeledMesh::triangle_count).sum();
                        let assets = o.assets.assets.len();
                        for (publ, m) in out.meshes.iter().zip(o.meshes) {
                            publ.publish(m)?;
                        }
                        out.assets.publish(o.assets)?;
                        out.lanes.publish(o.lanes)?;
                        out.report.publish(o.report)?;
                        runs += 1;
                        tracing::info!(parent: node.span(), tiles, triangles, assets, seconds = secs, "reconstructed");
                        if p.exit_after > 0 && runs >= p.exit_after {
                            // Reliable DDS writers must stay until their readers have
                            // acknowledged everything (up to exit_linger_s).
                            let until = Instant::now() + Duration::from_secs_f64(p.exit_linger_s);
                            let left = || until.saturating_duration_since(Instant::now());
                            let mut acked = out.meshes.iter().all(|m| m.wait_for_acks(left()));
                            acked &= out.assets.wait_for_acks(left()) && out.lanes.wait_for_acks(left());
                            acked &= out.report.wait_for_acks(left());
                            if !acked {
                                tracing::warn!(parent: node.span(), "exit_after: not every subscriber acknowledged the outputs within exit_linger_s");
                            }
                            tracing::info!(parent: node.span(), runs, "exit_after reached: exiting");
                            break;
                        }
                    }
                    Ok(Err(e)) => {
                        failures += 1;
                        tracing::warn!(parent: node.span(), failures, "reconstruction failed: {e}");
                    }
                    Err(_) => {
                        failures += 1;
                        tracing::error!(parent: node.span(), failures, "reconstruction panicked");
                    }
                }
            }
        }
        let have = input.tiles.len();
        let counted = p.tiles > 0 && have >= p.tiles;
        if dirty && job.is_none() && have > 0 && (counted || last_tile.elapsed() >= idle) {
            dirty = false;
            let tiles = if p.keep_after_flush { input.tiles.clone() } else { std::mem::take(&mut input.tiles) };
            let frame = input.frame.clone().filter(|f| !f.is_empty()).unwrap_or_else(|| p.frame.clone());
            let job_input = JobInput {
                cloud: Cloud::concat(tiles),
                header: Header { stamp: input.stamp.clone(), frame_id: frame },
                tiles: have,
                skipped: input.skipped,
                malformed: sub.stats().malformed,
            };
            if !p.keep_after_flush {
                input.clear();
            }
            let params = p.clone();
            tracing::info!(parent: node.span(), tiles = have, points = job_input.cloud.len(), "reconstruction started");
            let h = std::thread::Builder::new()
                .name("reconstructor".into())
                .spawn(move || {
                    let r = reconstruct(&job_input.cloud, &params.recon).map_err(|e| e.to_string())?;
                    outputs(&r, &job_input, &params)
                })
                .map_err(|e| format!("{name}: starting the reconstruction thread: {e}"))?;
            job = Some((h, Instant::now(), have));
        }
        if n == 0 {
            if let Some(m) = sub.recv_timeout(Duration::from_millis(20))? {
                if accept(node, &mut input, &m.into_owned(), p.max_points) {
                    last_tile = Instant::now();
                    dirty = true;
                }
            }
        }
    }
    if job.is_some() {
        tracing::warn!(parent: node.span(), "stopped during a reconstruction: its result is abandoned");
    }
    tracing::info!(parent: node.span(), topic = %input.topic, received = input.received, skipped = input.skipped,
        malformed = sub.stats().malformed, pending_tiles = input.tiles.len(), runs, failures, "stopped");
    Ok(())
}

/// The node kind, for launch files and `tjy node run reconstructor`.
pub fn kind() -> NodeKind {
    NodeKind::new::<ReconstructorParams>(
        "reconstructor",
        "labelled (fused) cloud tiles → /recon/mesh/{road,markings,buildings,vegetation,poles}, /recon/assets, /recon/lanes (empty), /recon/report",
        run,
    )
}
