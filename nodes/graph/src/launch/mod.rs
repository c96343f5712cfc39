//! Launch files (`launch_configs/*.launch.yaml`): a graph of nodes with its transports,
//! composition (one process per node, or one process), params, remaps, namespaces,
//! respawn, and an optional bag to play or record alongside.
//!
//! Loading validates everything before anything starts, and every error names the file,
//! the line and the key: unknown node, unknown or mistyped param, duplicate name,
//! missing bag or params file, unknown transport, inproc across processes.

mod locate;
mod nodes;
mod run;
pub mod stop;

pub use locate::Lines;
pub use nodes::{test_nodes, NodeKind, RunError};
pub use run::{run, run_single_node, LaunchReport, NodeReport};
pub use stop::Stop;

use crate::params::Params;
use crate::transport::Backend;
use crate::GraphContext;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

/// A transport, as written in launch files.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// ROS 2 DDS (ros2-client): wire compatible with any ROS 2 graph, across hosts.
    #[default]
    Dds,
    /// iceoryx2 zero-copy shared memory between processes of one host.
    Iceoryx2,
    /// `Arc` hand-off between nodes of one process (`composition: single_process`).
    Inproc,
}

impl From<Transport> for Backend {
    fn from(t: Transport) -> Self {
        match t {
            Transport::Dds => Backend::Dds,
            Transport::Iceoryx2 => Backend::Iceoryx2,
            Transport::Inproc => Backend::Inproc,
        }
    }
}

/// How the nodes of a graph are hosted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Composition {
    /// One supervised process per node (a node killed or crashed alone can be respawned).
    #[default]
    Processes,
    /// Every node a thread of one process, like a ROS 2 component container.
    SingleProcess,
}

fn one() -> f64 {
    1.0
}
fn root_ns() -> String {
    "/".into()
}
fn half() -> f64 {
    0.5
}
fn shutdown_default() -> f64 {
    1.5
}
fn ready_default() -> f64 {
    60.0
}
fn zstd() -> String {
    "zstd".into()
}

/// Play a bag into the graph (`tjy bag play`), started after the nodes, stopped first.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BagPlay {
    /// Bag folder or `.mcap` file (relative: to the working directory, else to the launch file).
    pub path: String,
    #[serde(default = "one")]
    pub rate: f64,
    #[serde(default, rename = "loop")]
    pub looped: bool,
    #[serde(default)]
    pub start_offset_s: f64,
    /// Only these topics (all when empty).
    #[serde(default)]
    pub topics: Vec<String>,
    /// Topic remaps `FROM: TO` applied while playing.
    #[serde(default)]
    pub remap: BTreeMap<String, String>,
    /// Publish `/clock` from the bag's log times.
    #[serde(default)]
    pub clock: bool,
    /// Subscribers elsewhere (another machine's launch) to wait for before playing, per
    /// topic: `{ /uav/cloud: 1 }`. This launch's own nodes and recorder are counted
    /// without it.
    #[serde(default)]
    pub expect: BTreeMap<String, usize>,
    /// How long to wait for the subscribers (default: the launch's `ready_timeout_s`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wait_s: Option<f64>,
    /// After the last message, stay until the graph stops (it stops the players once
    /// every other node has ended). Over iceoryx2 a sample lives in its publisher's
    /// memory: a subscriber busy when the player sent (a segmenter labelling a tile) and
    /// not yet connected to it would lose what it sent if the player left.
    #[serde(default = "yes")]
    pub linger: bool,
}

fn yes() -> bool {
    true
}

/// `bag_play`: one bag, or a list of bags played side by side (one player each, all
/// started together: e.g. a drive and a survey cloud recorded apart).
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum BagPlays {
    One(BagPlay),
    Many(Vec<BagPlay>),
}

impl BagPlays {
    pub fn list(&self) -> &[BagPlay] {
        match self {
            BagPlays::One(b) => std::slice::from_ref(b),
            BagPlays::Many(v) => v,
        }
    }
}

/// What the launch does when a node exits for good (not respawned), as ROS 2 launch's
/// `on_exit`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum OnExit {
    /// Nothing: the rest of the graph runs on.
    #[default]
    Continue,
    /// Stop the whole graph (ordered shutdown), e.g. after a batch node wrote its result.
    Shutdown,
}

/// Record topics of the graph (`tjy bag record`), started first, stopped last.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BagRecord {
    /// Output folder (must not exist yet).
    pub dir: String,
    pub topics: Vec<String>,
    /// zstd | lz4 | none
    #[serde(default = "zstd")]
    pub compression: String,
}

/// One node of the graph.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct NodeEntry {
    /// Which node (`tjy node list` shows them).
    pub node: String,
    /// Unique within its namespace.
    pub name: String,
    #[serde(default = "root_ns")]
    pub namespace: String,
    /// The node's parameters (override those of `params_file`).
    #[serde(default)]
    pub params: BTreeMap<String, serde_json::Value>,
    /// A ROS 2 parameter file (`name: ros__parameters: ...`, or `/**:`).
    #[serde(default)]
    pub params_file: Option<String>,
    /// Topic remaps `FROM: TO` (resolved like the node's own topic names).
    #[serde(default)]
    pub remap: BTreeMap<String, String>,
    /// Restart the node when it exits or is killed (not after a stop).
    #[serde(default)]
    pub respawn: bool,
    /// First respawn delay; doubles after each quick failure, up to 30 s.
    #[serde(default = "half")]
    pub respawn_delay_s: f64,
    /// `shutdown`: when this node exits for good (a clean exit, or a failure that is not
    /// respawned), stop the graph.
    #[serde(default)]
    pub on_exit: OnExit,
    /// Pin the node to these CPUs (`[1]`, `[0, 1]`; empty: wherever the kernel puts it).
    /// A node started as a process is pinned before it runs; a node of a single-process
    /// graph pins its own thread. A subscriber on its publisher's CPU is woken by a
    /// context switch rather than by waking another CPU, which is most of a message's
    /// latency on machines whose idle CPUs halt (`tjy_graph::affinity`).
    #[serde(default)]
    pub cpus: Vec<usize>,
}

/// A launch file, as written.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LaunchFile {
    /// Transport of every topic not named in `topic_transport`.
    #[serde(default)]
    pub transport: Transport,
    /// Transport per (fully qualified, remapped) topic name.
    #[serde(default)]
    pub topic_transport: BTreeMap<String, Transport>,
    #[serde(default)]
    pub composition: Composition,
    #[serde(default)]
    pub bag_play: Option<BagPlays>,
    #[serde(default)]
    pub bag_record: Option<BagRecord>,
    /// After SIGTERM / Ctrl-C, how long nodes get to stop and drain before they are killed.
    #[serde(default = "shutdown_default")]
    pub shutdown_timeout_s: f64,
    /// Before the bag players start, how long to wait for every node to be ready (set up
    /// and waiting for input) and then for every played topic to have all the graph's
    /// subscribers matched; past it the players start anyway, with a warning.
    #[serde(default = "ready_default")]
    pub ready_timeout_s: f64,
    /// While the graph runs, hold a Linux PM QoS request (`/dev/cpu_dma_latency`) that
    /// keeps idle CPUs within this wake-up latency, in µs (0: idle CPUs poll). It cuts the
    /// time a blocked subscriber takes to wake for a message (iceoryx2 p50 ~145 → ~50 µs
    /// on the test VM) at the cost of busy idle cores; where the kernel has no cpuidle
    /// driver it binds nothing (idle CPUs halt), and `cpus` is the lever. Needs write access to the device;
    /// without it the graph runs on with a warning. Unset: no request.
    #[serde(default)]
    pub cpu_dma_latency_us: Option<u32>,
    pub nodes: Vec<NodeEntry>,
}

/// A validation error: `file:line: key: what`.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{file}:{}: {key}: {what}", line.map(|l| l.to_string()).unwrap_or_else(|| "?".into()))]
pub struct LaunchError {
    pub file: String,
    pub line: Option<usize>,
    pub key: String,
    pub what: String,
}

/// A node entry with its kind found and params merged and checked.
#[derive(Debug, Clone)]
pub struct ResolvedNode {
    pub entry: NodeEntry,
    pub kind: &'static str,
    pub params: Params,
}

impl ResolvedNode {
    pub fn fully_qualified_name(&self) -> String {
        format!("{}/{}", self.entry.namespace.trim_end_matches('/'), self.entry.name)
    }

    /// Build the node in the calling thread (nodes are not `Send`).
    pub fn build(&self, ctx: &GraphContext) -> Result<crate::Node, crate::CreateError> {
        let mut b = ctx.node(&self.entry.name).namespace(&self.entry.namespace).params(self.params.clone());
        for (from, to) in &self.entry.remap {
            b = b.remap(from, to);
        }
        b.build()
    }
}

/// A validated launch file.
#[derive(Debug, Clone)]
pub struct Launch {
    pub file: PathBuf,
    pub spec: LaunchFile,
    pub nodes: Vec<ResolvedNode>,
    /// Each `bag_play` entry's path, and `bag_record.dir`, resolved.
    pub bag_play_paths: Vec<PathBuf>,
    pub bag_record_dir: Option<PathBuf>,
}

impl Launch {
    /// The graph context the launch file describes (transports per graph and topic).
    pub fn context(&self) -> GraphContext {
        self.context_builder().build()
    }

    /// The context of this launch's nodes, to be adjusted before it is built.
    pub fn context_builder(&self) -> crate::GraphContextBuilder {
        let mut b = GraphContext::builder().backend(self.spec.transport.into());
        for (t, tr) in &self.spec.topic_transport {
            b = b.topic_backend(t, (*tr).into());
        }
        b
    }

    /// The bag players (`bag_play`, one or a list), in file order.
    pub fn bag_plays(&self) -> &[BagPlay] {
        self.spec.bag_play.as_ref().map(BagPlays::list).unwrap_or_default()
    }

    pub fn node(&self, name: &str) -> Option<&ResolvedNode> {
        self.nodes.iter().find(|n| n.entry.name == name || n.fully_qualified_name() == name)
    }
}

struct Checker<'a> {
    file: String,
    lines: Lines,
    base: &'a Path,
}

impl Checker<'_> {
    fn err(&self, key: &str, what: impl Into<String>) -> LaunchError {
        LaunchError { file: self.file.clone(), line: self.lines.line(key), key: key.into(), what: what.into() }
    }

    /// Relative paths: the working directory first, then the launch file's folder.
    fn path(&self, key: &str, p: &str) -> Result<PathBuf, LaunchError> {
        let direct = PathBuf::from(p);
        if direct.exists() {
            return Ok(direct);
        }
        if direct.is_absolute() {
            return Err(self.err(key, format!("{p} does not exist")));
        }
        let beside = self.base.join(p);
        if beside.exists() {
            return Ok(beside);
        }
        Err(self
            .err(key, format!("{p} does not exist (looked in the working directory and in {})", self.base.display())))
    }
}

/// `serde_path_to_error` paths name the struct holding an unknown key; add the key so the
/// line points at it.
fn refine(path: &str, msg: &str) -> String {
    if let Some(rest) = msg.strip_prefix("unknown field `") {
        if let Some(end) = rest.find('`') {
            let key = &rest[..end];
            if path == key || path.ends_with(&format!(".{key}")) {
                return path.to_string();
            }
            return if path.is_empty() || path == "." { key.into() } else { format!("{path}.{key}") };
        }
    }
    if path == "." {
        String::new()
    } else {
        path.to_string()
    }
}

/// Strip serde_yaml's own " at line L column C" (we print `file:line:` in front).
fn bare(msg: &str) -> String {
    match msg.find(" at line ") {
        Some(i) => msg[..i].to_string(),
        None => msg.to_string(),
    }
}

fn valid_token(s: &str) -> Result<(), String> {
    crate::node::validate_name_token(s)
}

/// Environment variables that override a launch file's `transport` and `composition`
/// (`tjy launch --transport --composition` sets them, so the node processes it starts,
/// which load the same file, inherit them).
pub const TRANSPORT_ENV: &str = "TJY_LAUNCH_TRANSPORT";
pub const COMPOSITION_ENV: &str = "TJY_LAUNCH_COMPOSITION";

/// Load and validate a launch file against the known node kinds, with the overrides of
/// [`TRANSPORT_ENV`] and [`COMPOSITION_ENV`] applied.
pub fn load(file: &Path, kinds: &[NodeKind]) -> Result<Launch, LaunchError> {
    let name = file.display().to_string();
    let text = std::fs::read_to_string(file).map_err(|e| LaunchError {
        file: name.clone(),
        line: None,
        key: String::new(),
        what: format!("cannot read: {e}"),
    })?;
    let env = |var: &str| std::env::var(var).ok().filter(|v| !v.is_empty());
    let bad = |var: &str, v: &str| LaunchError {
        file: name.clone(),
        line: None,
        key: var.into(),
        what: format!("'{v}' is not a valid value"),
    };
    let mut over = Overrides::default();
    if let Some(v) = env(TRANSPORT_ENV) {
        over.transport = Some(serde_yaml::from_str(&v).map_err(|_| bad(TRANSPORT_ENV, &v))?);
    }
    if let Some(v) = env(COMPOSITION_ENV) {
        over.composition = Some(serde_yaml::from_str(&v).map_err(|_| bad(COMPOSITION_ENV, &v))?);
    }
    parse_with(file, &text, kinds, &over)
}

/// What a run changes in a launch file without editing it.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    pub transport: Option<Transport>,
    pub composition: Option<Composition>,
}

/// Validate launch-file text (`file` is used for messages and relative paths).
pub fn parse(file: &Path, text: &str, kinds: &[NodeKind]) -> Result<Launch, LaunchError> {
    parse_with(file, text, kinds, &Overrides::default())
}

/// [`parse`], with `over` applied to the file's settings before they are checked.
pub fn parse_with(file: &Path, text: &str, kinds: &[NodeKind], over: &Overrides) -> Result<Launch, LaunchError> {
    let base = file.parent().map(Path::to_path_buf).unwrap_or_default();
    let c = Checker { file: file.display().to_string(), lines: Lines::of(text), base: &base };
    let de = serde_yaml::Deserializer::from_str(text);
    let spec: LaunchFile = serde_path_to_error::deserialize(de).map_err(|e| {
        let inner = e.inner().to_string();
        let key = refine(&e.path().to_string(), &inner);
        let line = c.lines.line(&key).or_else(|| e.inner().location().map(|l| l.line()));
        LaunchError { file: c.file.clone(), line, key, what: bare(&inner) }
    })?;
    let mut spec = spec;
    if let Some(t) = over.transport {
        spec.transport = t;
    }
    if let Some(k) = over.composition {
        spec.composition = k;
    }

    if spec.composition == Composition::Processes {
        if spec.transport == Transport::Inproc {
            return Err(c.err(
                "transport",
                "inproc carries messages only between nodes of one process: use `composition: single_process`, or dds / iceoryx2",
            ));
        }
        if let Some((t, _)) = spec.topic_transport.iter().find(|(_, tr)| **tr == Transport::Inproc) {
            return Err(c.err(&format!("topic_transport.{t}"), "inproc needs `composition: single_process`"));
        }
    }
    for t in spec.topic_transport.keys() {
        if !t.starts_with('/') {
            return Err(c.err(&format!("topic_transport.{t}"), "topic names here are fully qualified (start with '/')"));
        }
    }
    if !(spec.ready_timeout_s >= 0.0 && spec.ready_timeout_s <= 3600.0) {
        return Err(c.err("ready_timeout_s", format!("{} is out of range [0, 3600] s", spec.ready_timeout_s)));
    }
    if !(spec.shutdown_timeout_s > 0.0 && spec.shutdown_timeout_s <= 60.0) {
        return Err(c.err("shutdown_timeout_s", format!("{} is out of range (0, 60] s", spec.shutdown_timeout_s)));
    }

    let uses_inproc = spec.transport == Transport::Inproc;
    // A single-process launch runs the bag player and recorder as threads when the
    // binary provides them as node kinds (`tjy` does), so they reach inproc topics.
    let bags_in_process = spec.composition == Composition::SingleProcess
        && ["bag_player", "bag_recorder"].iter().all(|n| kinds.iter().any(|k| k.name == *n));
    let mut bag_play_paths = Vec::new();
    for bp in spec.bag_play.as_ref().map(BagPlays::list).unwrap_or_default() {
        let p = c.path("bag_play.path", &bp.path)?;
        crate::bag::read::bag_files(&p).map_err(|e| c.err("bag_play.path", e.to_string()))?;
        if !(bp.rate > 0.0 && bp.rate.is_finite()) {
            return Err(c.err("bag_play.rate", format!("{} is not a positive rate", bp.rate)));
        }
        if bp.start_offset_s < 0.0 {
            return Err(c.err("bag_play.start_offset_s", "must not be negative"));
        }
        if bp.wait_s.is_some_and(|w| !(0.0..=3600.0).contains(&w)) {
            return Err(c.err("bag_play.wait_s", "out of range [0, 3600] s"));
        }
        if uses_inproc && !bags_in_process {
            return Err(c.err("bag_play", "the bag player is a process of its own: it cannot reach inproc topics"));
        }
        bag_play_paths.push(p);
    }
    if spec.bag_play.as_ref().is_some_and(|b| b.list().is_empty()) {
        return Err(c.err("bag_play", "an empty list: name at least one bag, or leave bag_play out"));
    }
    let mut bag_record_dir = None;
    if let Some(br) = &spec.bag_record {
        if !["zstd", "lz4", "none"].contains(&br.compression.as_str()) {
            return Err(
                c.err("bag_record.compression", format!("unknown compression '{}' (zstd, lz4, none)", br.compression))
            );
        }
        if br.topics.is_empty() {
            return Err(c.err("bag_record.topics", "name at least one topic"));
        }
        if uses_inproc && !bags_in_process {
            return Err(c.err("bag_record", "the recorder is a process of its own: it cannot reach inproc topics"));
        }
        let d = PathBuf::from(&br.dir);
        bag_record_dir = Some(if d.is_absolute() { d } else { std::env::current_dir().unwrap_or_default().join(d) });
    }

    let mut seen = HashSet::new();
    let mut nodes = Vec::new();
    for (i, e) in spec.nodes.iter().enumerate() {
        let at = |k: &str| format!("nodes[{i}].{k}");
        let Some(kind) = kinds.iter().find(|k| k.name == e.node) else {
            let known: Vec<_> = kinds.iter().map(|k| k.name).collect();
            return Err(c.err(&at("node"), format!("unknown node '{}' (known: {})", e.node, known.join(", "))));
        };
        valid_token(&e.name).map_err(|why| c.err(&at("name"), format!("'{}': {why}", e.name)))?;
        if !e.namespace.starts_with('/') {
            return Err(c.err(&at("namespace"), format!("'{}' must start with '/'", e.namespace)));
        }
        for tok in e.namespace.split('/').filter(|t| !t.is_empty()) {
            valid_token(tok).map_err(|why| c.err(&at("namespace"), format!("'{tok}': {why}")))?;
        }
        let mut entry = e.clone();
        entry.namespace = if e.namespace == "/" { "/".into() } else { e.namespace.trim_end_matches('/').into() };
        let r = ResolvedNode { entry: entry.clone(), kind: kind.name, params: Params::new() };
        let fq = r.fully_qualified_name();
        if !seen.insert(fq.clone()) {
            return Err(c.err(&at("name"), format!("duplicate node name {fq}")));
        }
        if !e.cpus.is_empty() {
            crate::affinity::CpuSet::new(e.cpus.iter().copied())
                .and_then(|set| set.check_available())
                .map_err(|why| c.err(&at("cpus"), why.to_string()))?;
        }
        if !(e.respawn_delay_s >= 0.0 && e.respawn_delay_s <= 30.0) {
            return Err(c.err(&at("respawn_delay_s"), format!("{} is out of range [0, 30] s", e.respawn_delay_s)));
        }
        let mut params = Params::new();
        if let Some(pf) = &e.params_file {
            let p = c.path(&at("params_file"), pf)?;
            params = Params::from_ros_file(&p, &fq).map_err(|err| c.err(&at("params_file"), err.to_string()))?;
            if let Err((key, what)) = kind.check(&params) {
                let ptext = std::fs::read_to_string(&p).unwrap_or_default();
                let plines = Lines::of(&ptext);
                let bare_name = fq.rsplit('/').next().unwrap_or_default();
                let line = [fq.as_str(), bare_name, "/**"]
                    .iter()
                    .find_map(|s| plines.line(&format!("{s}.ros__parameters.{key}")).filter(|_| !key.is_empty()));
                return Err(LaunchError {
                    file: p.display().to_string(),
                    line,
                    key: format!("{fq}: ros__parameters.{key}"),
                    what,
                });
            }
        }
        let inline = serde_yaml::to_value(&e.params).ok().and_then(|v| v.as_mapping().cloned()).unwrap_or_default();
        params = params.merged_with(&Params::from_mapping(inline));
        if let Err((key, what)) = kind.check(&params) {
            let k = if key.is_empty() { at("params") } else { at(&format!("params.{key}")) };
            return Err(c.err(&k, what));
        }
        let ns = entry.namespace.trim_end_matches('/');
        for (from, to) in &e.remap {
            for (which, t) in [("from", from), ("to", to)] {
                crate::node::resolve_topic_name(ns, &e.name, t)
                    .map_err(|err| c.err(&at(&format!("remap.{from}")), format!("{which}: {err}")))?;
            }
        }
        nodes.push(ResolvedNode { entry, kind: kind.name, params });
    }
    if nodes.is_empty() && spec.bag_play.is_none() && spec.bag_record.is_none() {
        return Err(c.err("nodes", "the graph has no nodes"));
    }
    Ok(Launch { file: file.to_path_buf(), spec, nodes, bag_play_paths, bag_record_dir })
}

/// JSON schemas: the launch file (node entries typed by node kind, so an editor checks
/// `params` against the node's Config) and each node's params.
pub fn schemas(kinds: &[NodeKind]) -> BTreeMap<String, serde_json::Value> {
    let mut out = BTreeMap::new();
    let mut launch = serde_json::to_value(schemars::schema_for!(LaunchFile)).unwrap_or_default();
    let entry = launch.pointer("/$defs/NodeEntry").cloned().unwrap_or_default();
    let mut variants = Vec::new();
    for k in kinds {
        let params = k.schema();
        let mut p = serde_json::to_value(&params).unwrap_or_default();
        if let Some(o) = p.as_object_mut() {
            o.insert("$id".into(), format!("params/{}.schema.json", k.name).into());
        }
        out.insert(format!("params/{}.schema.json", k.name), p.clone());
        let mut v = entry.clone();
        if let Some(props) = v.pointer_mut("/properties").and_then(|p| p.as_object_mut()) {
            props.insert("node".into(), serde_json::json!({ "const": k.name, "description": k.about }));
            // The node's params schema, inlined (its own $defs lifted into the entry).
            let mut inline = p.clone();
            if let Some(o) = inline.as_object_mut() {
                o.remove("$schema");
                o.remove("$id");
                o.remove("$defs");
            }
            props.insert("params".into(), inline);
        }
        if let (Some(defs), Some(o)) = (p.get("$defs").cloned(), v.as_object_mut()) {
            if let Some(root_defs) = launch.pointer_mut("/$defs").and_then(|d| d.as_object_mut()) {
                if let Some(d) = defs.as_object() {
                    for (name, s) in d {
                        root_defs.insert(name.clone(), s.clone());
                    }
                }
            }
            let _ = o;
        }
        variants.push(v);
    }
    if let Some(items) = launch.pointer_mut("/properties/nodes/items") {
        *items = serde_json::json!({ "oneOf": variants });
    }
    if let Some(o) = launch.as_object_mut() {
        o.insert("$id".into(), "launch.schema.json".into());
    }
    out.insert("launch.schema.json".into(), launch);
    out
}

#[cfg(test)]
mod tests;
