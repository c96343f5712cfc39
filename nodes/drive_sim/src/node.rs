//! The `drive_sim` node: the same drive simulator, publishing live (in real time, or at a
//! rate factor) on the topics of ARCHITECTURE.md, so a graph runs as on a vehicle with
//! no bag.

use crate::drive::{DriveMsg, DriveSim};
use crate::scene::Scene;
use crate::world::WorldConfig;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};
use tjy_graph::launch::{NodeKind, RunError, Stop};
use tjy_graph::{Node, Qos};
use tjy_msgs::{Imu, LaserScan, NavSatFix, Odometry, TFMessage};

fn one() -> f64 {
    1.0
}
fn small() -> String {
    "small".into()
}
fn ten() -> f64 {
    10.0
}

/// Params of the `drive_sim` node.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DriveSimParams {
    #[serde(default)]
    pub seed: u64,
    /// small | default
    #[serde(default = "small")]
    pub preset: String,
    /// Simulated seconds per wall second.
    #[serde(default = "one")]
    pub rate: f64,
    /// Stop after this many simulated seconds (0: the whole route, every lap).
    #[serde(default)]
    pub duration_s: f64,
    /// 0: the preset's drive (the one-way route; the small preset stops it at 15 s).
    /// N ≥ 1: drive the world's closed circuit N times (about a minute a lap in the small
    /// world), for long live runs such as the soak (`launch_configs/soak.launch.yaml`).
    #[serde(default)]
    pub laps: u32,
    /// Before driving, wait until each of these topics has at least this many subscribers
    /// (as `bag_play.expect`): a vehicle's sensors do not wait, but a soak that checks no
    /// message was lost must not start before its readers (the recorder, lidar_ingest) are
    /// there. Empty: drive at once.
    #[serde(default)]
    pub expect: std::collections::BTreeMap<String, usize>,
    /// The longest wait for `expect` (s, ≤ 600); then the drive starts anyway, with a
    /// warning naming the topics short of readers.
    #[serde(default = "ten")]
    pub wait_s: f64,
    /// Stamp messages with the wall clock at publication instead of the simulated
    /// recording time.
    #[serde(default)]
    pub wall_stamps: bool,
}

fn run(node: &Node, stop: &Stop) -> Result<(), RunError> {
    let p: DriveSimParams = node.config()?;
    if !(p.rate > 0.0 && p.rate <= 100.0) {
        return Err(format!("{}: rate {} is out of range (0, 100]", node.fully_qualified_name(), p.rate).into());
    }
    if !(p.wait_s.is_finite() && (0.0..=600.0).contains(&p.wait_s)) {
        return Err(format!("{}: wait_s {} is out of range [0, 600]", node.fully_qualified_name(), p.wait_s).into());
    }
    let mut cfg = WorldConfig::preset(&p.preset, p.seed)?;
    if p.laps > 0 {
        cfg.drive.laps = p.laps;
        cfg.drive.max_duration_s = 0.0;
    }
    if p.duration_s > 0.0 {
        cfg.drive.max_duration_s = p.duration_s;
    }
    cfg.validate()?;
    let scene = Scene::generate(cfg.seed, &cfg.scene)?;
    let mut sim = DriveSim::new(&scene, cfg.drive.clone(), cfg.geo)?;
    let sensor = Qos::reliable(50);
    let scans: Vec<_> = cfg
        .drive
        .scanners
        .iter()
        .map(|s| node.publisher::<LaserScan>(&format!("/ips2/scan/{}", s.name), sensor))
        .collect::<Result<_, _>>()?;
    let fix = node.publisher::<NavSatFix>("/ips2/gnss/fix", sensor)?;
    let imu = node.publisher::<Imu>("/ips2/imu", Qos::reliable(400))?;
    let odom = node.publisher::<Odometry>("/ips2/odom", sensor)?;
    let truth = node.publisher::<Odometry>("/ips2/truth/odom", sensor)?;
    let tf = node.publisher::<TFMessage>("/tf_static", Qos::transient_local(1))?;
    let mut readers: Vec<(&str, Box<dyn Fn() -> usize + '_>)> = Vec::new();
    for s in &scans {
        readers.push((s.topic(), Box::new(|| s.full_subscriber_count())));
    }
    readers.push((fix.topic(), Box::new(|| fix.full_subscriber_count())));
    readers.push((imu.topic(), Box::new(|| imu.full_subscriber_count())));
    readers.push((odom.topic(), Box::new(|| odom.full_subscriber_count())));
    readers.push((truth.topic(), Box::new(|| truth.full_subscriber_count())));
    readers.push((tf.topic(), Box::new(|| tf.full_subscriber_count())));
    if let Some(t) = p.expect.keys().find(|t| !readers.iter().any(|(r, _)| r == t)) {
        let known: Vec<&str> = readers.iter().map(|(r, _)| *r).collect();
        return Err(format!(
            "{}: expect names {t}, which it does not publish ({})",
            node.fully_qualified_name(),
            known.join(", ")
        )
        .into());
    }
    let short = || -> Vec<String> {
        readers
            .iter()
            .filter_map(|(t, n)| {
                let want = p.expect.get(*t).copied().unwrap_or(0);
                let have = n();
                (have < want).then(|| format!("{t} ({have} of {want})"))
            })
            .collect()
    };
    let waited = Instant::now();
    while !short().is_empty() && waited.elapsed().as_secs_f64() < p.wait_s {
        if stop.sleep(Duration::from_millis(20)) {
            return Ok(());
        }
    }
    let missing = short();
    if !missing.is_empty() {
        tracing::warn!(parent: node.span(), "driving after {} s with readers missing: {}", p.wait_s, missing.join(", "));
    }
    let t0_ns = cfg.drive.start_time_ns;
    let shift = |stamp: i64| if p.wall_stamps { node.now_ns() } else { stamp };
    let mut msg = sim.tf_static();
    for t in &mut msg.transforms {
        t.header.stamp = tjy_msgs::Time::from_nanos(shift(t0_ns));
    }
    tf.publish(msg)?;
    let start = Instant::now();
    let dur = sim.duration();
    let slice = 0.1;
    let mut t = 0.0;
    let mut sent = 0u64;
    tracing::info!(parent: node.span(), duration_s = dur, laps = p.laps, rate = p.rate, "driving");
    'outer: while t < dur {
        let (msgs, _) = sim.slice(t, t + slice);
        for m in msgs {
            let due = Duration::from_secs_f64((m.stamp_ns() - t0_ns) as f64 / 1e9 / p.rate);
            if let Some(w) = due.checked_sub(start.elapsed()) {
                if stop.sleep(w) {
                    break 'outer;
                }
            }
            if stop.is_stopped() {
                break 'outer;
            }
            let stamp = tjy_msgs::Time::from_nanos(shift(m.stamp_ns()));
            match m {
                DriveMsg::Scan(k, mut s) => {
                    s.header.stamp = stamp;
                    scans[k].publish(s)?
                }
                DriveMsg::Fix(mut f) => {
                    f.header.stamp = stamp;
                    fix.publish(f)?
                }
                DriveMsg::Imu(mut i) => {
                    i.header.stamp = stamp;
                    imu.publish(i)?
                }
                DriveMsg::Odom(mut o) => {
                    o.header.stamp = stamp;
                    odom.publish(o)?
                }
                DriveMsg::Truth(mut o) => {
                    o.header.stamp = stamp;
                    truth.publish(o)?
                }
            }
            sent += 1;
        }
        t += slice;
    }
    tracing::info!(parent: node.span(), sent, "drive finished");
    Ok(())
}

/// The node kind, for launch files and `tjy node run drive_sim`.
pub fn kind() -> NodeKind {
    NodeKind::new::<DriveSimParams>("drive_sim", "the IP-S2 drive simulator, publishing live", run)
}
