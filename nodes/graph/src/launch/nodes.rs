//! Node kinds a launch file can name, and the two test nodes (`test_talker`,
//! `test_listener`) that exercise launching: transports, remaps, respawn, shutdown.

use super::stop::Stop;
use crate::params::Params;
use crate::{Node, Qos};
use schemars::JsonSchema;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::time::{Duration, Instant};
use tjy_msgs::{CloudLayout, Header, PointCloud2};

pub type RunError = Box<dyn std::error::Error + Send + Sync>;

/// A kind of node: its name in launch files, its params type, and how it runs. `run`
/// gets the built node and a stop token; it returns after the stop, once its queues are
/// drained.
#[derive(Clone, Copy)]
pub struct NodeKind {
    pub name: &'static str,
    pub about: &'static str,
    check: fn(&Params) -> Result<(), (String, String)>,
    schema: fn() -> schemars::Schema,
    pub run: fn(&Node, &Stop) -> Result<(), RunError>,
}

impl std::fmt::Debug for NodeKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "NodeKind({})", self.name)
    }
}

fn check_config<C: DeserializeOwned>(p: &Params) -> Result<(), (String, String)> {
    let v = serde_yaml::Value::Mapping(p.mapping().clone());
    serde_path_to_error::deserialize::<_, C>(v).map(|_| ()).map_err(|e| {
        let msg = e.inner().to_string();
        (super::refine(&e.path().to_string(), &msg), msg)
    })
}

fn schema_of<C: JsonSchema>() -> schemars::Schema {
    schemars::schema_for!(C)
}

impl NodeKind {
    /// A node kind whose params are the Config `C` (serde defaults, `deny_unknown_fields`).
    pub fn new<C: DeserializeOwned + JsonSchema>(
        name: &'static str,
        about: &'static str,
        run: fn(&Node, &Stop) -> Result<(), RunError>,
    ) -> Self {
        Self { name, about, check: check_config::<C>, schema: schema_of::<C>, run }
    }

    /// Check params against the Config: `Err((key path, message))`.
    pub fn check(&self, p: &Params) -> Result<(), (String, String)> {
        (self.check)(p)
    }

    pub fn schema(&self) -> schemars::Schema {
        (self.schema)()
    }
}

fn chatter() -> String {
    "chatter".into()
}
fn twenty() -> f64 {
    20.0
}
fn sixteen() -> u32 {
    16
}

/// `test_talker`: publishes small PointCloud2s whose `frame_id` is `<pid>#<seq>`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TalkerConfig {
    /// Topic (resolved in the node's namespace, then remapped).
    #[serde(default = "chatter")]
    pub topic: String,
    /// Messages per second.
    #[serde(default = "twenty")]
    pub rate_hz: f64,
    /// Points per cloud.
    #[serde(default = "sixteen")]
    pub points: u32,
    /// Stop after this many messages (0: until stopped).
    #[serde(default)]
    pub count: u64,
}

fn sixty_four() -> usize {
    64
}

/// `test_listener`: subscribes and appends one JSON line per message to `output`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ListenerConfig {
    #[serde(default = "chatter")]
    pub topic: String,
    /// File the lines go to (none: count only).
    #[serde(default)]
    pub output: Option<String>,
    /// Reliable history depth.
    #[serde(default = "sixty_four")]
    pub depth: usize,
}

fn run_talker(node: &Node, stop: &Stop) -> Result<(), RunError> {
    let cfg: TalkerConfig = node.config()?;
    if !(cfg.rate_hz > 0.0 && cfg.rate_hz <= 10_000.0) {
        return Err(
            format!("{}: rate_hz {} is out of range (0, 10000]", node.fully_qualified_name(), cfg.rate_hz).into()
        );
    }
    let publisher = node.publisher::<PointCloud2>(&cfg.topic, Qos::reliable(64))?;
    let layout = CloudLayout::xyzi();
    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz);
    let start = Instant::now();
    let pid = std::process::id();
    tracing::info!(parent: node.span(), topic = publisher.topic(), "talking");
    let mut seq = 0u64;
    while !stop.is_stopped() && (cfg.count == 0 || seq < cfg.count) {
        let due = start + period.mul_f64(seq as f64);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            if stop.sleep(wait) {
                break;
            }
        }
        let mut meta = layout.zeroed_cloud(Header::new(node.now_ns(), &format!("{pid}#{seq}")), 0);
        meta.width = cfg.points;
        meta.row_step = layout.point_step * cfg.points;
        let s = seq;
        publisher.publish_cloud_with(&meta, |buf| {
            tjy_msgs::pointcloud::write_xyzi(buf, (0..cfg.points).map(|k| [k as f32, s as f32, 0.0, 1.0]));
        })?;
        seq += 1;
    }
    tracing::info!(parent: node.span(), sent = seq, "talker stopped");
    Ok(())
}

fn run_listener(node: &Node, stop: &Stop) -> Result<(), RunError> {
    let cfg: ListenerConfig = node.config()?;
    let mut sub = node.subscriber::<PointCloud2>(&cfg.topic, Qos::reliable(cfg.depth.max(1)))?;
    let mut out = match &cfg.output {
        Some(p) => Some(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(p)
                .map_err(|e| format!("{}: output {p}: {e}", node.fully_qualified_name()))?,
        ),
        None => None,
    };
    let pid = std::process::id();
    let mut received = 0u64;
    let mut write = |frame: &str, received: &mut u64| -> Result<(), RunError> {
        *received += 1;
        if let Some(f) = out.as_mut() {
            writeln!(f, "{}", serde_json::json!({ "frame": frame, "listener_pid": pid }))?;
        }
        Ok(())
    };
    tracing::info!(parent: node.span(), topic = sub.topic(), "listening");
    while !stop.is_stopped() {
        if let Some(s) = sub.recv_timeout(Duration::from_millis(20))? {
            write(&s.view().header().frame_id, &mut received)?;
        }
    }
    // Drain what is already queued, then stop.
    while let Some(s) = sub.recv_timeout(Duration::from_millis(30))? {
        write(&s.view().header().frame_id, &mut received)?;
    }
    let malformed = sub.stats().malformed;
    if let Some(f) = out.as_mut() {
        writeln!(f, "{}", serde_json::json!({ "stopped": true, "received": received, "listener_pid": pid }))?;
        f.flush()?;
    }
    tracing::info!(parent: node.span(), received, malformed, "listener stopped");
    Ok(())
}

/// The test nodes, for launch tests and for trying a graph out.
pub fn test_nodes() -> Vec<NodeKind> {
    vec![
        NodeKind::new::<TalkerConfig>("test_talker", "publishes small test clouds at a fixed rate", run_talker),
        NodeKind::new::<ListenerConfig>(
            "test_listener",
            "subscribes and logs each message as a JSON line",
            run_listener,
        ),
    ]
}
