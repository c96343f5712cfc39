//! A recorded drive through the same core, without a graph: `bag → Ingest → tiles`.
//! Used by `tjy ingest --drive`, the accuracy tests and the throughput bench.

use crate::ingest::{Ingest, IngestConfig, IngestStats, Tile};
use std::path::Path;
use tjy_graph::bag::BagReader;
use tjy_msgs::{Imu, LaserScan, NavSatFix, Odometry, RosMessage, TFMessage};

/// Which topics carry what (the node's defaults).
#[derive(Debug, Clone)]
pub struct Topics {
    pub scans: Vec<String>,
    pub gnss: String,
    pub imu: String,
    pub odom: String,
    pub tf_static: String,
}

impl Default for Topics {
    fn default() -> Self {
        Self {
            scans: ["left", "right", "rear"].iter().map(|s| format!("/ips2/scan/{s}")).collect(),
            gnss: "/ips2/gnss/fix".into(),
            imu: "/ips2/imu".into(),
            odom: "/ips2/odom".into(),
            tf_static: "/tf_static".into(),
        }
    }
}

/// The decoded messages of a drive that the ingest uses, in bag order.
#[derive(Debug, Clone)]
pub enum DriveInput {
    Scan(u8, LaserScan),
    Fix(NavSatFix),
    Imu(Imu),
    Odom(Odometry),
    Tf(TFMessage),
}

impl DriveInput {
    pub fn push(&self, core: &mut Ingest) {
        match self {
            DriveInput::Scan(k, m) => core.push_scan(*k, m),
            DriveInput::Fix(m) => core.push_fix(m),
            DriveInput::Imu(m) => core.push_imu(m),
            DriveInput::Odom(m) => core.push_odom(m),
            DriveInput::Tf(m) => core.push_tf(m),
        }
    }
}

fn decode<T: RosMessage>(topic: &str, data: &[u8]) -> Result<T, String> {
    T::from_cdr(data).map_err(|e| format!("{topic}: a {} does not decode: {e}", T::DESCRIPTOR.ros_name()))
}

/// Read every input message of `bag`; messages that do not decode are reported in the
/// second list (the drive goes on without them).
///
/// # Errors
/// The bag cannot be opened.
pub fn read_drive(bag: &Path, topics: &Topics) -> Result<(Vec<DriveInput>, Vec<String>), String> {
    let reader = BagReader::open(bag).map_err(|e| format!("{}: {e}", bag.display()))?;
    let mut out = Vec::new();
    let mut bad = Vec::new();
    for m in reader.messages() {
        let t: &str = &m.topic;
        let r = if let Some(k) = topics.scans.iter().position(|s| s == t) {
            decode::<LaserScan>(t, &m.data).map(|s| DriveInput::Scan(k as u8, s))
        } else if t == topics.gnss {
            decode(t, &m.data).map(DriveInput::Fix)
        } else if t == topics.imu {
            decode(t, &m.data).map(DriveInput::Imu)
        } else if t == topics.odom {
            decode(t, &m.data).map(DriveInput::Odom)
        } else if t == topics.tf_static {
            decode(t, &m.data).map(DriveInput::Tf)
        } else {
            continue;
        };
        match r {
            Ok(i) => out.push(i),
            Err(e) => bad.push(e),
        }
    }
    Ok((out, bad))
}

/// Run `inputs` through a fresh core, polling after each message as the node does;
/// every tile goes to `on_tile`.
///
/// # Errors
/// An out-of-range parameter.
pub fn run(inputs: &[DriveInput], cfg: IngestConfig, mut on_tile: impl FnMut(Tile)) -> Result<Ingest, String> {
    let mut core = Ingest::new(cfg)?;
    for (i, m) in inputs.iter().enumerate() {
        m.push(&mut core);
        // Poll as often as a node would at this message rate (it batches what is queued).
        if i % 16 == 15 {
            for t in core.poll() {
                on_tile(t);
            }
        }
    }
    for t in core.poll().into_iter().chain(core.flush()) {
        on_tile(t);
    }
    Ok(core)
}

/// `run` on a bag, returning all tiles and the statistics.
///
/// # Errors
/// The bag cannot be opened or a parameter is out of range.
pub fn ingest_bag(bag: &Path, cfg: IngestConfig, topics: &Topics) -> Result<(Vec<Tile>, IngestStats), String> {
    let (inputs, bad) = read_drive(bag, topics)?;
    for b in &bad {
        tracing::warn!("{b}");
    }
    let mut tiles = Vec::new();
    let core = run(&inputs, cfg, |t| tiles.push(t))?;
    let mut stats = core.stats();
    if !bad.is_empty() {
        stats.dropped.insert("undecodable".into(), bad.len() as u64);
    }
    Ok((tiles, stats))
}

/// The poses of an `Odometry` topic of `bag` (e.g. the test world's `/ips2/truth/odom`)
/// as a track, for georeferencing with a known trajectory.
///
/// # Errors
/// The bag cannot be opened, or the topic holds fewer than two poses.
pub fn read_pose_track(bag: &Path, topic: &str) -> Result<crate::ins::PoseTrack, String> {
    use crate::ins::{Pose, Uq, V3};
    let reader = BagReader::open(bag).map_err(|e| format!("{}: {e}", bag.display()))?;
    let poses: Vec<Pose> = reader
        .messages()
        .filter(|m| &*m.topic == topic)
        .filter_map(|m| Odometry::from_cdr(&m.data).ok())
        .map(|o| {
            let (p, q) = (&o.pose.pose.position, &o.pose.pose.orientation);
            Pose {
                t_ns: o.header.stamp.as_nanos(),
                p: V3::new(p.x, p.y, p.z),
                q: Uq::new_normalize(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z)),
            }
        })
        .collect();
    if poses.len() < 2 {
        return Err(format!("{}: {topic} holds {} poses, a track needs two", bag.display(), poses.len()));
    }
    Ok(crate::ins::PoseTrack { poses })
}

/// Every scan of `inputs` georeferenced with a given track (no estimation): the
/// reference the estimated trajectory is compared against, and the georeferencing bench.
///
/// # Errors
/// An out-of-range parameter.
pub fn georeference_with_track(
    inputs: &[DriveInput],
    cfg: &IngestConfig,
    track: &crate::ins::PoseTrack,
) -> Result<Vec<crate::GeoPoint>, String> {
    let mut core = Ingest::new(cfg.clone())?;
    let mut stats = IngestStats::default();
    let mut scans = Vec::new();
    for m in inputs {
        match m {
            DriveInput::Tf(t) => core.push_tf(t),
            DriveInput::Scan(k, s) => scans.push(crate::ingest::PendingScan::new(*k, s, cfg, &mut stats)),
            _ => {}
        }
    }
    let mounts = scans.iter().map(|s| (s.frame.clone(), core.mount(&s.frame))).collect();
    Ok(crate::ingest::georeference(&scans, &mounts, track, cfg.body_box).0)
}
