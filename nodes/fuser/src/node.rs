//! The `fuser` node: accumulates the labelled laser tiles (`/lidar/cloud_labeled`, the
//! target, frame `map`) and image tiles (`/uav/cloud_labeled`, the source, frame
//! `uav_map`), runs [`crate::fuse()`] on everything received once both inputs are complete,
//! and publishes, all reliable + transient local (depth 1) so late subscribers get the
//! latest result:
//! - `/fused/cloud_labeled`: every finite laser point, then every finite image point moved
//!   into the laser frame, every field kept (label, intensity, rgb, …) plus `fused_from`
//!   (uint8: 0 laser, 1 UAV), as the `tjy fuse` command writes it; frame: the laser's;
//! - `/fuser/report`: a `tjy_msgs/RegistrationReport` (the all-class transform, fitness,
//!   RMSE curve, degenerate flag and reason, and the whole [`crate::FuseReport`] as JSON);
//! - `/tf`: the transform `map → uav_map` (header frame the laser's, child frame the
//!   image's: `p_map = T · p_uav_map`).
//!
//! **When inputs are complete.** Tiles stream in with no end-of-stream marker (a replayed
//! bag and a live graph look the same), so a fusion starts when both inputs hold at least
//! one tile and either
//! - `laser_tiles` / `uav_tiles` (when not 0) tiles have arrived on each input, or
//! - no tile has arrived on either input for `idle_flush_s` wall seconds (the bag ended,
//!   the drive is over).
//!
//! Tiles that arrive later (a live drive going on, a second flight) are added, and the
//! next idle period (or tile count) fuses everything again; the new outputs replace the
//! old ones. The fusion runs on its own thread, so the node keeps draining its inputs (and
//! answers a stop) while it computes; at a stop a fusion in progress is abandoned and
//! nothing pending is fused.
//!
//! A message that decodes but is not a usable cloud (no x/y/z, fields that overrun the
//! point step, data shorter than the points need), or whose frame differs from the first
//! tile of its input, is counted, logged (first 5, then every 100th) and skipped; a tile
//! that would take an input past `max_points` is skipped the same way.
//!
//! **Long runs.** With `map_voxel_m` > 0 each input is a voxel map: a tile adds only its
//! points in voxels no earlier point took, so a vehicle that drives the same streets again
//! adds only what earlier passes missed, and the node's memory is bounded by the mapped
//! surface at that resolution, not by the drive's length (a 30-minute soak of the test
//! world's circuit: 10 cm saturates within ~2 laps, 5 cm was still filling after 7;
//! `BENCHMARKS.md`). A tile keeps only the capacity its kept points need. A fusion that
//! fails (too few points, a bad config) is logged and counted; the node keeps running.
//! A degenerate registration is published (flagged in the report) with a warning.

use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use tjy_cloud::{from_pointcloud2, to_pointcloud2, Cloud, XyzType};
use tjy_graph::launch::{NodeKind, RunError, Stop};
use tjy_graph::{Node, Publisher, Qos, Subscriber};
use tjy_msgs::{
    Header, PointCloud2, PointField, Quaternion, RegistrationReport, TFMessage, Time, Transform, TransformStamped,
    Vector3,
};

use crate::{fuse, FuseConfig, Fused, WallClock};

fn s(v: &str) -> String {
    v.to_string()
}
fn laser_topic() -> String {
    s("/lidar/cloud_labeled")
}
fn uav_topic() -> String {
    s("/uav/cloud_labeled")
}
fn fused_topic() -> String {
    s("/fused/cloud_labeled")
}
fn report_topic() -> String {
    s("/fuser/report")
}
fn tf_topic() -> String {
    s("/tf")
}
fn map_frame() -> String {
    s("map")
}
fn uav_frame() -> String {
    s("uav_map")
}
fn idle() -> f64 {
    5.0
}
fn max_points() -> usize {
    100_000_000
}
fn fuse_config() -> FuseConfig {
    FuseConfig { per_class: true, ..FuseConfig::default() }
}

/// Params of the `fuser` node.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FuserParams {
    /// Labelled laser tiles: the target, fixed.
    #[serde(default = "laser_topic")]
    pub laser_topic: String,
    /// Labelled image tiles: the source, moved onto the laser.
    #[serde(default = "uav_topic")]
    pub uav_topic: String,
    #[serde(default = "fused_topic")]
    pub fused_topic: String,
    #[serde(default = "report_topic")]
    pub report_topic: String,
    #[serde(default = "tf_topic")]
    pub tf_topic: String,
    /// Frames of the transform when the tiles carry none (else the tiles' frames).
    #[serde(default = "map_frame")]
    pub map_frame: String,
    #[serde(default = "uav_frame")]
    pub uav_frame: String,
    /// Fuse after this many wall seconds without a new tile on either input (0, 600].
    #[serde(default = "idle")]
    pub idle_flush_s: f64,
    /// Fuse as soon as this many laser tiles (and `uav_tiles` image tiles) have arrived;
    /// 0: unknown, wait for the idle period.
    #[serde(default)]
    pub laser_tiles: usize,
    #[serde(default)]
    pub uav_tiles: usize,
    /// Most points kept per input (a memory guard); tiles beyond it are skipped.
    #[serde(default = "max_points")]
    pub max_points: usize,
    /// Keep one point per voxel of this side (m) per input, the first to arrive, across
    /// tiles (a voxel map; bounded memory on long drives over the same ground); 0: keep
    /// every point.
    #[serde(default)]
    pub map_voxel_m: f64,
    /// After every fusion also write the fused cloud to each of these files (the format
    /// by extension: `.ply`, `.las`, `.laz`, `.pcd`; each written atomically, as
    /// `tjy fuse --out` writes it); empty: none.
    #[serde(default)]
    pub out_files: Vec<String>,
    /// After every fusion also write the whole registration report here (the
    /// `tjy fuse --report` JSON), atomically; empty: none.
    #[serde(default)]
    pub report_file: String,
    /// The registration (`tjy_fuser::FuseConfig`; the `tjy fuse --config` JSON). Default:
    /// the library's defaults with the per-class road and façade steps on.
    #[serde(default = "fuse_config")]
    pub fuse: FuseConfig,
}

/// One input's tiles.
struct Input {
    topic: String,
    default_frame: String,
    tiles: Vec<Cloud>,
    points: usize,
    frame: Option<String>,
    float64: bool,
    skipped: u64,
    /// The voxels taken (`map_voxel_m` > 0), as i32 indices (12 bytes a voxel: ±2^31
    /// voxels of 1 cm reach ±21,000 km from the map origin).
    voxels: std::collections::HashSet<[i32; 3]>,
    /// Points dropped as already mapped.
    merged: u64,
}

impl Input {
    fn new(topic: &str, default_frame: &str) -> Self {
        Input {
            topic: topic.to_string(),
            default_frame: default_frame.to_string(),
            tiles: Vec::new(),
            points: 0,
            frame: None,
            float64: false,
            skipped: 0,
            voxels: std::collections::HashSet::new(),
            merged: 0,
        }
    }

    fn frame(&self) -> String {
        self.frame.clone().filter(|f| !f.is_empty()).unwrap_or_else(|| self.default_frame.clone())
    }

    /// Adds `msg`, or says why it is skipped.
    fn push(&mut self, msg: &PointCloud2, max_points: usize, voxel: f64) -> Result<(), String> {
        let mut cloud = from_pointcloud2(msg).map_err(|e| e.to_string())?;
        if let Some(f) = &self.frame {
            if *f != msg.header.frame_id {
                return Err(format!("frame '{}' differs from the first tile's '{f}'", msg.header.frame_id));
            }
        }
        // New voxels of this tile, committed only once the tile is accepted (below).
        let mut fresh = std::collections::HashSet::new();
        if voxel > 0.0 {
            let before = cloud.len();
            let mut keep = Vec::with_capacity(before);
            for (i, p) in cloud.xyz.iter().enumerate() {
                let key = tjy_cloud::voxel::voxel_key(*p, voxel).map_err(|e| e.to_string())?;
                let key = match key {
                    Some([x, y, z]) => match (i32::try_from(x), i32::try_from(y), i32::try_from(z)) {
                        (Ok(x), Ok(y), Ok(z)) => Some([x, y, z]),
                        _ => return Err(format!("point {i} at {p:?} is out of the voxel map's reach")),
                    },
                    None => None,
                };
                keep.push(key.is_some_and(|k| !self.voxels.contains(&k) && fresh.insert(k)));
            }
            cloud.retain_indices(|i| keep[i]);
            // Held to the end of the run: only what was kept (a late lap keeps a few %).
            cloud.shrink_to_fit();
        }
        if self.points + cloud.len() > max_points {
            return Err(format!("{} more points would pass max_points = {max_points}", cloud.len()));
        }
        self.frame = Some(msg.header.frame_id.clone());
        self.float64 |= msg.fields.iter().any(|f| f.name == "x" && f.datatype == PointField::FLOAT64);
        self.merged += (msg.width as u64 * msg.height as u64).saturating_sub(cloud.len() as u64);
        self.voxels.extend(fresh);
        self.points += cloud.len();
        self.tiles.push(cloud);
        Ok(())
    }
}

/// The outputs of one fusion, ready to publish.
struct Outputs {
    cloud: PointCloud2,
    report: RegistrationReport,
    tf: TFMessage,
    /// Why `out_files` / `report_file` were not (all) written.
    write_error: Option<String>,
}

/// Writes the fused cloud to every file of `files` and the report to `report` (when not
/// empty); the first failure, naming its file.
fn write_files(f: &Fused, files: &[String], report: &str) -> Result<(), String> {
    for path in files {
        tjy_cloud::write(path, &f.cloud, tjy_cloud::Encoding::Binary).map_err(|e| format!("{path}: {e}"))?;
    }
    if !report.is_empty() {
        let text = serde_json::to_string_pretty(&f.report).map_err(|e| format!("{report}: {e}"))? + "\n";
        tjy_cloud::io::write_atomic(std::path::Path::new(report), text.as_bytes())
            .map_err(|e| format!("{report}: {e}"))?;
    }
    Ok(())
}

fn transform_msg(t: &Isometry3<f64>) -> Transform {
    let (v, q) = (t.translation.vector, t.rotation.quaternion());
    Transform {
        translation: Vector3 { x: v.x, y: v.y, z: v.z },
        rotation: Quaternion { x: q.i, y: q.j, z: q.k, w: q.w },
    }
}

/// The three messages of a fusion `f` (see the module docs).
fn outputs(f: &Fused, stamp: Time, target_frame: &str, source_frame: &str, xyz: XyzType) -> Result<Outputs, String> {
    let header = Header { stamp, frame_id: target_frame.to_string() };
    let transform = transform_msg(&f.target_from_source);
    let all = f.report.fine.first();
    let report = RegistrationReport {
        header: header.clone(),
        child_frame_id: source_frame.to_string(),
        transform: transform.clone(),
        degenerate: f.report.degenerate,
        reason: f.report.reason.clone().unwrap_or_default(),
        fitness: all.map_or(0.0, |s| s.fitness),
        rmse_m: all.map_or(f64::NAN, |s| s.rmse_m),
        curve_m: all.map(|s| s.curve_m.clone()).unwrap_or_default(),
        report_json: serde_json::to_string(&f.report).map_err(|e| format!("report: {e}"))?,
    };
    let tf = TFMessage {
        transforms: vec![TransformStamped {
            header: header.clone(),
            child_frame_id: source_frame.to_string(),
            transform,
        }],
    };
    Ok(Outputs { cloud: to_pointcloud2(&f.cloud, header, xyz), report, tf, write_error: None })
}

type Job = JoinHandle<Result<Outputs, String>>;

struct Out {
    cloud: Publisher<PointCloud2>,
    report: Publisher<RegistrationReport>,
    tf: Publisher<TFMessage>,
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

/// Adds `m` to `input` (and its stamp to the latest), or counts and logs why not; whether
/// it was added.
fn accept(node: &Node, input: &mut Input, m: &PointCloud2, p: &FuserParams, stamp: &mut Time) -> bool {
    match input.push(m, p.max_points, p.map_voxel_m) {
        Ok(()) => {
            if m.header.stamp.as_nanos() > stamp.as_nanos() {
                *stamp = m.header.stamp.clone();
            }
            true
        }
        Err(e) => {
            input.skipped += 1;
            if input.skipped <= 5 || input.skipped.is_multiple_of(100) {
                tracing::warn!(parent: node.span(), topic = %input.topic, skipped = input.skipped, "unusable cloud skipped: {e}");
            }
            false
        }
    }
}

fn run(node: &Node, stop: &Stop) -> Result<(), RunError> {
    let p: FuserParams = node.config()?;
    let name = node.fully_qualified_name();
    if !(p.idle_flush_s > 0.0 && p.idle_flush_s <= 600.0) {
        return Err(format!("{name}: idle_flush_s {} is out of range (0, 600]", p.idle_flush_s).into());
    }
    p.fuse.check().map_err(|e| format!("{name}: fuse: {e}"))?;
    if !(p.map_voxel_m.is_finite() && p.map_voxel_m >= 0.0) {
        return Err(format!("{name}: map_voxel_m {} is not a finite size ≥ 0", p.map_voxel_m).into());
    }
    let latched = Qos::transient_local(1);
    let out = Out {
        cloud: node.publisher::<PointCloud2>(&p.fused_topic, latched)?,
        report: node.publisher::<RegistrationReport>(&p.report_topic, latched)?,
        tf: node.publisher::<TFMessage>(&p.tf_topic, latched)?,
    };
    let mut subs = [
        node.subscriber::<PointCloud2>(&p.laser_topic, Qos::reliable(16))?,
        node.subscriber::<PointCloud2>(&p.uav_topic, Qos::reliable(16))?,
    ];
    let mut inputs = [Input::new(&p.laser_topic, &p.map_frame), Input::new(&p.uav_topic, &p.uav_frame)];
    let wanted = [p.laser_tiles, p.uav_tiles];
    tracing::info!(parent: node.span(), laser = %p.laser_topic, uav = %p.uav_topic, fused = out.cloud.topic(), "fusing");
    let idle = Duration::from_secs_f64(p.idle_flush_s);
    let mut last_tile = Instant::now();
    let mut stamp = Time::default();
    let mut dirty = false;
    let mut job: Option<(Job, Instant, [usize; 2])> = None;
    let (mut fusions, mut failures) = (0u64, 0u64);
    while !stop.is_stopped() {
        // Messages received, and tiles added (an unusable message does not restart the idle
        // period nor trigger another fusion).
        let (mut n, mut added) = (0, 0);
        for (k, sub) in subs.iter_mut().enumerate() {
            let input = &mut inputs[k];
            n += drain(sub, 64, |m| added += usize::from(accept(node, input, m, &p, &mut stamp)))?;
        }
        if added > 0 {
            last_tile = Instant::now();
            dirty = true;
        }
        if job.as_ref().is_some_and(|(h, _, _)| h.is_finished()) {
            if let Some((h, t0, tiles)) = job.take() {
                let secs = t0.elapsed().as_secs_f64();
                match h.join() {
                    Ok(Ok(o)) => {
                        if o.report.degenerate {
                            tracing::warn!(parent: node.span(), reason = %o.report.reason, "degenerate registration (published, flagged)");
                        }
                        if let Some(e) = &o.write_error {
                            failures += 1;
                            tracing::warn!(parent: node.span(), failures, "output files not written (outputs published): {e}");
                        }
                        let points = o.cloud.width;
                        out.cloud.publish(o.cloud)?;
                        out.tf.publish(o.tf)?;
                        out.report.publish(o.report)?;
                        fusions += 1;
                        tracing::info!(parent: node.span(), laser_tiles = tiles[0], uav_tiles = tiles[1], points, seconds = secs, "fused");
                    }
                    Ok(Err(e)) => {
                        failures += 1;
                        tracing::warn!(parent: node.span(), failures, "fusion failed: {e}");
                    }
                    Err(_) => {
                        failures += 1;
                        tracing::error!(parent: node.span(), failures, "fusion panicked");
                    }
                }
            }
        }
        let have = [inputs[0].tiles.len(), inputs[1].tiles.len()];
        let counted = (0..2).all(|k| wanted[k] > 0 && have[k] >= wanted[k]);
        if dirty && job.is_none() && have.iter().all(|&h| h > 0) && (counted || last_tile.elapsed() >= idle) {
            dirty = false;
            let target = Cloud::concat(inputs[0].tiles.clone());
            let source = Cloud::concat(inputs[1].tiles.clone());
            let (tf, sf) = (inputs[0].frame(), inputs[1].frame());
            let xyz = if inputs.iter().any(|i| i.float64) { XyzType::F64 } else { XyzType::F32 };
            let config = p.fuse.clone();
            let (files, report_file) = (p.out_files.clone(), p.report_file.clone());
            let stamp = stamp.clone();
            tracing::info!(parent: node.span(), laser_points = target.len(), uav_points = source.len(), "fusion started");
            let h = std::thread::Builder::new()
                .name("fuser".into())
                .spawn(move || {
                    let f = fuse(&source, &target, &config, &WallClock::start()).map_err(|e| e.to_string())?;
                    let mut o = outputs(&f, stamp, &tf, &sf, xyz)?;
                    o.write_error = write_files(&f, &files, &report_file).err();
                    Ok(o)
                })
                .map_err(|e| format!("{name}: starting the fusion thread: {e}"))?;
            job = Some((h, Instant::now(), have));
        }
        if n == 0 {
            // Nothing came: wait a little on the laser input (the one that streams).
            if let Some(m) = subs[0].recv_timeout(Duration::from_millis(20))? {
                if accept(node, &mut inputs[0], &m.into_owned(), &p, &mut stamp) {
                    last_tile = Instant::now();
                    dirty = true;
                }
            }
        }
    }
    if job.is_some() {
        tracing::warn!(parent: node.span(), "stopped during a fusion: its result is abandoned");
    }
    for (i, sub) in inputs.iter().zip(&subs) {
        tracing::info!(parent: node.span(), topic = %i.topic, tiles = i.tiles.len(), points = i.points, merged = i.merged, skipped = i.skipped, malformed = sub.stats().malformed, "input");
    }
    tracing::info!(parent: node.span(), fusions, failures, "stopped");
    Ok(())
}

/// The node kind, for launch files and `tjy node run fuser`.
pub fn kind() -> NodeKind {
    NodeKind::new::<FuserParams>(
        "fuser",
        "labelled laser + UAV tiles → /fused/cloud_labeled, /fuser/report and map → uav_map on /tf",
        run,
    )
}
