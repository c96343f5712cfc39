//! The `lidar_ingest` node: subscriptions in, [`Ingest`] in the middle, tiles out on
//! `/lidar/cloud` (reliable, depth 8) and the map origin on `/lidar/map_origin` (a
//! `NavSatFix`, transient local, so late joiners get it).
//!
//! One thread polls every subscription and runs the core, so the result depends on message stamps only, not on which transport delivered what when.
//! End of input is seen as `idle_flush_s` without messages (a bag ended, a sensor cable
//! came loose) or the stop: then everything pending is flushed as a last tile.

use crate::ingest::{Ingest, IngestConfig};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};
use tjy_graph::launch::{NodeKind, RunError, Stop};
use tjy_graph::{Node, Publisher, Qos, Subscriber};
use tjy_msgs::RosMessage;
use tjy_msgs::{Header, Imu, LaserScan, NavSatFix, NavSatStatus, Odometry, PointCloud2, TFMessage};

fn scan_topics() -> Vec<String> {
    ["left", "right", "rear"].iter().map(|s| format!("/ips2/scan/{s}")).collect()
}
fn s(v: &str) -> String {
    v.to_string()
}
fn gnss() -> String {
    s("/ips2/gnss/fix")
}
fn imu() -> String {
    s("/ips2/imu")
}
fn odom() -> String {
    s("/ips2/odom")
}
fn tf() -> String {
    s("/tf_static")
}
fn cloud() -> String {
    s("/lidar/cloud")
}
fn origin() -> String {
    s("/lidar/map_origin")
}
fn idle() -> f64 {
    1.0
}

/// Params of the `lidar_ingest` node.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LidarIngestParams {
    /// LaserScan topics; a point's `scanner` field is the index in this list.
    #[serde(default = "scan_topics")]
    pub scan_topics: Vec<String>,
    #[serde(default = "gnss")]
    pub gnss_topic: String,
    #[serde(default = "imu")]
    pub imu_topic: String,
    #[serde(default = "odom")]
    pub odom_topic: String,
    #[serde(default = "tf")]
    pub tf_static_topic: String,
    #[serde(default = "cloud")]
    pub cloud_topic: String,
    #[serde(default = "origin")]
    pub origin_topic: String,
    /// Flush pending points after this many wall seconds without input.
    #[serde(default = "idle")]
    pub idle_flush_s: f64,
    /// Estimator, filters and tiling.
    #[serde(default)]
    pub ingest: IngestConfig,
}

/// Take what `sub` has now (at most `max`), without waiting.
fn drain<T: RosMessage + Clone>(sub: &mut Subscriber<T>, max: usize, mut f: impl FnMut(T)) -> Result<usize, RunError> {
    let mut n = 0;
    while n < max {
        match sub.recv_timeout(Duration::ZERO)? {
            Some(m) => f(m.into_owned()),
            None => break,
        }
        n += 1;
    }
    Ok(n)
}

fn publish_tiles(
    node: &Node,
    out: &Publisher<PointCloud2>,
    tiles: Vec<crate::Tile>,
    cfg: &IngestConfig,
) -> Result<(), RunError> {
    for t in tiles {
        let c = t.to_cloud(&cfg.map_frame, cfg.xyz_f32);
        tracing::debug!(parent: node.span(), points = t.points.len(), "tile");
        out.publish(c)?;
    }
    Ok(())
}

fn run(node: &Node, stop: &Stop) -> Result<(), RunError> {
    let p: LidarIngestParams = node.config()?;
    let name = node.fully_qualified_name();
    if p.scan_topics.is_empty() || p.scan_topics.len() > 255 {
        return Err(format!("{name}: scan_topics: 1 to 255 topics expected, {} given", p.scan_topics.len()).into());
    }
    if !(p.idle_flush_s > 0.0 && p.idle_flush_s <= 600.0) {
        return Err(format!("{name}: idle_flush_s {} is out of range (0, 600]", p.idle_flush_s).into());
    }
    let mut core = Ingest::new(p.ingest.clone()).map_err(|e| format!("{name}: ingest.{e}"))?;
    let out = node.publisher::<PointCloud2>(&p.cloud_topic, Qos::reliable(8))?;
    let origin_pub = node.publisher::<NavSatFix>(&p.origin_topic, Qos::transient_local(1))?;
    let mut scans = p
        .scan_topics
        .iter()
        .map(|t| node.subscriber::<LaserScan>(t, Qos::reliable(50)))
        .collect::<Result<Vec<_>, _>>()?;
    let sensor = Qos::reliable(400);
    let mut fix = node.subscriber::<NavSatFix>(&p.gnss_topic, sensor)?;
    let mut imu = node.subscriber::<Imu>(&p.imu_topic, sensor)?;
    let mut odom = node.subscriber::<Odometry>(&p.odom_topic, sensor)?;
    let mut tf = node.subscriber::<TFMessage>(&p.tf_static_topic, Qos::transient_local(16))?;
    tracing::info!(parent: node.span(), cloud = out.topic(), "ingesting");
    let mut last_input = Instant::now();
    let mut dirty = false;
    let mut origin_sent = false;
    let idle = Duration::from_secs_f64(p.idle_flush_s);
    // One thread polls every subscription (iceoryx2 ports are not `Send`); when a round
    // finds nothing it waits on the IMU, the fastest stream.
    loop {
        let stopped = stop.is_stopped();
        let mut n = drain(&mut tf, 64, |m| core.push_tf(&m))?;
        for (k, sub) in scans.iter_mut().enumerate() {
            n += drain(sub, 256, |m| core.push_scan(k as u8, &m))?;
        }
        n += drain(&mut fix, 256, |m| core.push_fix(&m))?;
        n += drain(&mut odom, 256, |m| core.push_odom(&m))?;
        n += drain(&mut imu, 1024, |m| core.push_imu(&m))?;
        if n > 0 {
            last_input = Instant::now();
            dirty = true;
            let tiles = core.poll();
            publish_tiles(node, &out, tiles, &p.ingest)?;
        } else if !stopped {
            if let Some(m) = imu.recv_timeout(Duration::from_millis(5))? {
                core.push_imu(&m.into_owned());
                last_input = Instant::now();
                dirty = true;
            }
        }
        if !origin_sent {
            if let Some(o) = core.origin() {
                origin_pub.publish(NavSatFix {
                    header: Header::new(0, &p.ingest.map_frame),
                    status: NavSatStatus { status: NavSatStatus::STATUS_FIX, service: 0 },
                    latitude: o.latitude_deg,
                    longitude: o.longitude_deg,
                    altitude: o.altitude_m,
                    ..Default::default()
                })?;
                origin_sent = true;
            }
        }
        if dirty && (stopped || last_input.elapsed() >= idle) {
            let tiles = core.flush();
            publish_tiles(node, &out, tiles, &p.ingest)?;
            dirty = false;
            let st = core.stats();
            tracing::info!(
                parent: node.span(),
                scans = st.scans,
                points = st.points,
                tiles = st.tiles,
                dropped = ?st.dropped,
                "flushed"
            );
        }
        if stopped {
            break;
        }
    }
    Ok(())
}

/// The node kind, for launch files and `tjy node run lidar_ingest`.
pub fn kind() -> NodeKind {
    NodeKind::new::<LidarIngestParams>(
        "lidar_ingest",
        "IP-S2 scans + GNSS/IMU/odometry → georeferenced /lidar/cloud tiles",
        run,
    )
}
