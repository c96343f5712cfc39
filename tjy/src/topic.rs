//! `tjy topic`: publish test clouds, echo topics as JSON.

use crate::parse_backend;
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use serde_json::json;
use sha2::{Digest, Sha256};
use std::time::{Duration, Instant};
use tjy_graph::{Backend, Event, GraphContext, Qos, Subscriber};
use tjy_msgs::{CloudLayout, Header, Imu, LaserScan, NavSatFix, Odometry, PointCloud2, RosMessage, TFMessage};

#[derive(Subcommand, Debug)]
pub enum TopicCommand {
    /// Publish K synthetic PointCloud2 (x y z intensity float32, frame `map`,
    /// header.stamp = send time) and exit.
    PubTestCloud(PubTestCloud),
    /// Print one JSON object per received message, then exit.
    Echo(Echo),
    /// Topics on the graph: DDS discovery (names and types) and live iceoryx2 services.
    List(ListArgs),
    /// Message rate of a topic (mean, min/max/std of the period) over a sliding window.
    Hz(HzArgs),
}

#[derive(Args, Debug)]
pub struct ListArgs {
    /// dds, iceoryx2, or both (default).
    #[arg(long, value_parser = parse_backend)]
    pub transport: Option<Backend>,
    /// Seconds to listen for DDS discovery before answering.
    #[arg(long, default_value_t = 2.0)]
    pub wait: f64,
    /// Also show tjy's internal topics (DDS chunk streams of large messages).
    #[arg(long)]
    pub all: bool,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct HzArgs {
    pub topic: String,
    #[arg(long, default_value = "dds", value_parser = parse_backend)]
    pub transport: Backend,
    /// Message type (pkg/msg/Name). Over DDS it is discovered when left out.
    #[arg(long = "type")]
    pub msg_type: Option<String>,
    /// Periods in the sliding window.
    #[arg(long, default_value_t = 1000)]
    pub window: usize,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Print one JSON object at the end instead of a report every second.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub qos: QosArgs,
}

#[derive(Args, Debug)]
pub struct QosArgs {
    /// QoS profile: reliable, sensor_data or transient_local.
    #[arg(long, default_value = "reliable")]
    pub qos: String,
    /// History depth.
    #[arg(long, default_value_t = 10)]
    pub depth: usize,
}

impl QosArgs {
    pub fn qos(&self) -> Result<Qos> {
        Ok(match self.qos.as_str() {
            "reliable" => Qos::reliable(self.depth),
            "sensor_data" | "best_effort" => Qos { depth: self.depth, ..Qos::sensor_data() },
            "transient_local" => Qos::transient_local(self.depth),
            other => bail!("unknown QoS profile '{other}' (reliable, sensor_data, transient_local)"),
        })
    }
}

#[derive(Args, Debug)]
pub struct PubTestCloud {
    pub topic: String,
    #[arg(long, default_value_t = 1000)]
    pub points: usize,
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    #[arg(long, default_value_t = 10)]
    pub count: u64,
    #[arg(long, default_value = "dds", value_parser = parse_backend)]
    pub transport: Backend,
    /// Wait up to this many seconds for at least one subscriber before publishing.
    #[arg(long, default_value_t = 5.0)]
    pub wait: f64,
    #[command(flatten)]
    pub qos: QosArgs,
}

#[derive(Args, Debug)]
pub struct Echo {
    pub topic: String,
    #[arg(long, default_value = "dds", value_parser = parse_backend)]
    pub transport: Backend,
    /// Exit after this many good messages (malformed ones are printed and do not count).
    #[arg(long, default_value_t = 1)]
    pub count: u64,
    /// Message type (pkg/msg/Name).
    #[arg(long = "type", default_value = "sensor_msgs/msg/PointCloud2")]
    pub msg_type: String,
    /// Print JSON (the only format for now; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
    /// Give up (exit 2) after this many seconds without reaching --count.
    #[arg(long, default_value_t = 60.0)]
    pub timeout: f64,
    #[command(flatten)]
    pub qos: QosArgs,
}

pub fn run(c: TopicCommand) -> Result<()> {
    match c {
        TopicCommand::PubTestCloud(a) => pub_test_cloud(a),
        TopicCommand::Echo(a) => echo(a),
        TopicCommand::List(a) => list(a),
        TopicCommand::Hz(a) => hz(a),
    }
}

/// Test cloud `i`: a flat grid with a little height, intensity from the index.
pub fn fill_test_points(buf: &mut [u8], i: u64) {
    let n = buf.len() / 16;
    let side = (n as f64).sqrt().ceil().max(1.0) as usize;
    tjy_msgs::pointcloud::write_xyzi(
        buf,
        (0..n).map(|k| {
            let (x, y) = ((k % side) as f32 * 0.1, (k / side) as f32 * 0.1);
            [x, y, 0.01 * ((k as u64 + i) % 7) as f32, ((k as u64 * 13 + i) % 256) as f32]
        }),
    );
}

fn pub_test_cloud(a: PubTestCloud) -> Result<()> {
    let ctx = GraphContext::with_backend(a.transport);
    let node = ctx.node("tjy_pub_test_cloud").build()?;
    let publisher = node.publisher::<PointCloud2>(&a.topic, a.qos.qos()?)?;
    if !publisher.wait_for_subscribers(1, Duration::from_secs_f64(a.wait)) {
        tracing::warn!("no subscriber after {}s; publishing anyway", a.wait);
    }
    let period = Duration::from_secs_f64(1.0 / a.rate.max(1e-6));
    let start = Instant::now();
    let layout = CloudLayout::xyzi();
    for i in 0..a.count {
        // Schedule against the start, not the previous send, so rates do not drift.
        let due = start + period.mul_f64(i as f64);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let mut meta = layout.zeroed_cloud(Header::new(tjy_graph::clock::wall_ns(), "map"), 0);
        meta.width = a.points as u32;
        meta.row_step = layout.point_step * a.points as u32;
        publisher.publish_cloud_with(&meta, |buf| fill_test_points(buf, i))?;
    }
    // Reliable DDS writers must stay until the last samples are acknowledged.
    std::thread::sleep(Duration::from_millis(500));
    Ok(())
}

/// The JSON `tjy topic echo` prints for one message.
pub trait EchoJson: RosMessage {
    fn echo_json(&self) -> serde_json::Value;
}

fn stamp_ns(h: &Header) -> i64 {
    h.stamp.as_nanos()
}

impl EchoJson for NavSatFix {
    fn echo_json(&self) -> serde_json::Value {
        json!({"type": "sensor_msgs/msg/NavSatFix", "stamp_ns": stamp_ns(&self.header), "frame_id": self.header.frame_id,
            "status": self.status.status, "service": self.status.service, "latitude": self.latitude,
            "longitude": self.longitude, "altitude": self.altitude,
            "position_covariance": self.position_covariance, "position_covariance_type": self.position_covariance_type})
    }
}

impl EchoJson for Imu {
    fn echo_json(&self) -> serde_json::Value {
        let q = &self.orientation;
        let (w, a) = (&self.angular_velocity, &self.linear_acceleration);
        json!({"type": "sensor_msgs/msg/Imu", "stamp_ns": stamp_ns(&self.header), "frame_id": self.header.frame_id,
            "orientation": [q.x, q.y, q.z, q.w], "angular_velocity": [w.x, w.y, w.z],
            "linear_acceleration": [a.x, a.y, a.z]})
    }
}

impl EchoJson for LaserScan {
    fn echo_json(&self) -> serde_json::Value {
        json!({"type": "sensor_msgs/msg/LaserScan", "stamp_ns": stamp_ns(&self.header), "frame_id": self.header.frame_id,
            "angle_min": self.angle_min, "angle_max": self.angle_max, "angle_increment": self.angle_increment,
            "ranges": self.ranges.len(), "intensities": self.intensities.len()})
    }
}

impl EchoJson for Odometry {
    fn echo_json(&self) -> serde_json::Value {
        let p = &self.pose.pose.position;
        json!({"type": "nav_msgs/msg/Odometry", "stamp_ns": stamp_ns(&self.header), "frame_id": self.header.frame_id,
            "child_frame_id": self.child_frame_id, "position": [p.x, p.y, p.z]})
    }
}

impl EchoJson for TFMessage {
    fn echo_json(&self) -> serde_json::Value {
        let t: Vec<_> = self
            .transforms
            .iter()
            .map(|t| {
                json!({"parent": t.header.frame_id, "child": t.child_frame_id,
            "stamp_ns": stamp_ns(&t.header)})
            })
            .collect();
        json!({"type": "tf2_msgs/msg/TFMessage", "transforms": t})
    }
}

fn cloud_json(v: &tjy_msgs::PointCloud2View<'_>) -> serde_json::Value {
    let fields: Vec<_> = v
        .meta
        .fields
        .iter()
        .map(|f| {
            json!({"name": f.name, "offset": f.offset,
        "datatype": f.datatype, "count": f.count})
        })
        .collect();
    json!({"type": "sensor_msgs/msg/PointCloud2", "stamp_ns": stamp_ns(v.header()), "frame_id": v.header().frame_id,
        "width": v.meta.width, "height": v.meta.height, "point_step": v.meta.point_step, "row_step": v.meta.row_step,
        "is_dense": v.meta.is_dense, "fields": fields, "data_sha256": hex(&Sha256::digest(v.data))})
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn echo_loop<T: RosMessage>(
    mut sub: Subscriber<T>,
    a: &Echo,
    mut to_json: impl FnMut(&tjy_graph::Sample<T>) -> serde_json::Value,
) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs_f64(a.timeout);
    let mut good = 0;
    while good < a.count {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            eprintln!("tjy topic echo: timeout after {}s with {good} of {} messages", a.timeout, a.count);
            std::process::exit(2);
        }
        match sub.next_event(left)? {
            Some(Event::Message(s)) => {
                println!("{}", to_json(&s));
                good += 1;
            }
            Some(Event::Malformed(m)) => println!("{}", json!({"error": m.to_string()})),
            None => {}
        }
    }
    Ok(())
}

fn echo(a: Echo) -> Result<()> {
    let ctx = GraphContext::with_backend(a.transport);
    let node = ctx.node("tjy_echo").build()?;
    let qos = a.qos.qos()?;
    let ty = tjy_msgs::registry::by_name(&a.msg_type)
        .with_context(|| format!("unknown message type '{}'", a.msg_type))?
        .descriptor
        .ros_name();
    macro_rules! generic {
        ($t:ty) => {
            echo_loop(node.subscriber::<$t>(&a.topic, qos)?, &a, |s| match s.get() {
                Some(m) => m.echo_json(),
                None => json!({"error": "message not in local memory"}),
            })
        };
    }
    match ty.as_str() {
        "sensor_msgs/msg/PointCloud2" => {
            echo_loop(node.subscriber::<PointCloud2>(&a.topic, qos)?, &a, |s| cloud_json(&s.view()))
        }
        "sensor_msgs/msg/NavSatFix" => generic!(NavSatFix),
        "sensor_msgs/msg/Imu" => generic!(Imu),
        "sensor_msgs/msg/LaserScan" => generic!(LaserScan),
        "nav_msgs/msg/Odometry" => generic!(Odometry),
        "tf2_msgs/msg/TFMessage" => generic!(TFMessage),
        other => bail!("tjy topic echo does not print {other} yet"),
    }
}

fn list(a: ListArgs) -> Result<()> {
    let mut rows: Vec<(String, String, &str)> = Vec::new();
    if a.transport.is_none_or(|t| t == Backend::Dds) {
        let ctx = GraphContext::with_backend(Backend::Dds);
        let dds = ctx.dds()?;
        // Announce ourselves so peers answer discovery quickly, then listen.
        let _node = ctx.node("tjy_topic_list").build()?;
        std::thread::sleep(Duration::from_secs_f64(a.wait.max(0.0)));
        for (name, ty) in dds.discovered_topics() {
            if a.all || !(name.ends_with("/_chunks") || name == "/ros_discovery_info") {
                rows.push((name, ty, "dds"));
            }
        }
    }
    if a.transport.is_none_or(|t| t == Backend::Iceoryx2) {
        let domain = std::env::var("TJY_SHM_DOMAIN").unwrap_or_else(|_| "default".into());
        for name in tjy_graph::transport::shm::list_topics(&domain)? {
            rows.push((name, String::new(), "iceoryx2"));
        }
    }
    if a.transport == Some(Backend::Inproc) {
        bail!("inproc topics live inside one process: there is nothing to list from outside");
    }
    if a.json {
        let v: Vec<_> = rows.iter().map(|(n, t, tr)| json!({"name": n, "type": t, "transport": tr})).collect();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for (n, t, tr) in rows {
            println!("{n:<40} {:<36} {tr}", if t.is_empty() { "-" } else { &t });
        }
    }
    Ok(())
}

/// Rate statistics of arrival times over a sliding window.
#[derive(Debug, Default)]
struct RateWindow {
    last: Option<Instant>,
    periods: std::collections::VecDeque<f64>,
    window: usize,
    total: u64,
}

impl RateWindow {
    fn arrive(&mut self, t: Instant) {
        self.total += 1;
        if let Some(l) = self.last {
            self.periods.push_back((t - l).as_secs_f64());
            if self.periods.len() > self.window.max(1) {
                self.periods.pop_front();
            }
        }
        self.last = Some(t);
    }

    fn stats(&self) -> Option<serde_json::Value> {
        let n = self.periods.len();
        if n == 0 {
            return None;
        }
        let mean = self.periods.iter().sum::<f64>() / n as f64;
        let var = self.periods.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / n as f64;
        let min = self.periods.iter().copied().fold(f64::INFINITY, f64::min);
        let max = self.periods.iter().copied().fold(0.0, f64::max);
        Some(json!({"rate_hz": if mean > 0.0 { 1.0 / mean } else { 0.0 }, "min_period_s": min, "max_period_s": max,
            "std_dev_s": var.sqrt(), "window": n, "messages": self.total}))
    }
}

fn hz_loop<T: RosMessage>(a: &HzArgs) -> Result<()> {
    let ctx = GraphContext::with_backend(a.transport);
    let node = ctx.node("tjy_topic_hz").build()?;
    let mut sub: Subscriber<T> = node.subscriber::<T>(&a.topic, a.qos.qos()?)?;
    tjy_graph::launch::stop::install_signal_handlers();
    let mut w = RateWindow { window: a.window, ..Default::default() };
    let start = Instant::now();
    let mut next_report = start + Duration::from_secs(1);
    loop {
        if tjy_graph::launch::stop::signalled() || a.duration.is_some_and(|d| start.elapsed().as_secs_f64() >= d) {
            break;
        }
        if let Some(Event::Message(_)) = sub.next_event(Duration::from_millis(50))? {
            w.arrive(Instant::now());
        }
        if !a.json && Instant::now() >= next_report {
            next_report += Duration::from_secs(1);
            match w.stats() {
                Some(s) => println!(
                    "average rate: {:.3}\n\tmin: {:.4}s max: {:.4}s std dev: {:.5}s window: {}",
                    s["rate_hz"].as_f64().unwrap_or(0.0),
                    s["min_period_s"].as_f64().unwrap_or(0.0),
                    s["max_period_s"].as_f64().unwrap_or(0.0),
                    s["std_dev_s"].as_f64().unwrap_or(0.0),
                    s["window"]
                ),
                None => println!("no new messages"),
            }
        }
    }
    let mut v = w.stats().unwrap_or_else(|| json!({"messages": w.total, "rate_hz": 0.0}));
    v["topic"] = json!(sub.topic());
    v["type"] = json!(T::DESCRIPTOR.ros_name());
    v["malformed"] = json!(sub.stats().malformed);
    if a.json {
        println!("{v}");
    }
    Ok(())
}

fn hz(a: HzArgs) -> Result<()> {
    let ty = match &a.msg_type {
        Some(t) => t.clone(),
        None if a.transport == Backend::Dds => {
            let ctx = GraphContext::with_backend(Backend::Dds);
            let _node = ctx.node("tjy_topic_hz_probe").build()?;
            let dds = ctx.dds()?;
            let end = Instant::now() + Duration::from_secs(5);
            loop {
                if let Some((_, t)) = dds.discovered_topics().into_iter().find(|(n, _)| *n == a.topic) {
                    break t;
                }
                if Instant::now() > end {
                    bail!("{}: not discovered within 5 s (give --type to wait for it)", a.topic);
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        }
        None => "sensor_msgs/msg/PointCloud2".into(),
    };
    macro_rules! typed {
        ($($t:ty),*) => {
            match ty.as_str() {
                $(n if n == <$t as RosMessage>::DESCRIPTOR.ros_name() => hz_loop::<$t>(&a),)*
                other => bail!("{}: type {other} is not one tjy knows", a.topic),
            }
        };
    }
    {
        use tjy_msgs::*;
        known_types!(typed)
    }
}
