//! `tjy bag`: inspect MCAP bags.

use crate::parse_backend;
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tjy_graph::bag::{BagCompression, BagOptions, BagWriter};
use tjy_graph::clock::wall_ns;
use tjy_graph::{Backend, GraphContext, Qos};
use tjy_msgs::{MsgDescriptor, RosMessage};

/// The message types `bag record` and `bag play` handle, as one list for both.
macro_rules! known_types {
    ($m:ident) => {
        $m!(
            PointCloud2,
            NavSatFix,
            Imu,
            Odometry,
            LaserScan,
            Image,
            CompressedImage,
            CameraInfo,
            TFMessage,
            MarkerArray,
            PoseStamped,
            Mesh,
            MessageChunk,
            Clock
        )
    };
}

#[derive(Subcommand, Debug)]
pub enum BagCommand {
    /// Topics, types, counts, time span, size and compression of a bag (a `.mcap` file or
    /// a rosbag2 folder); damaged bags report what is damaged and what was recovered.
    Info(InfoArgs),
    /// Replay a bag: timing from log times, scheduled against the bag's start (no drift).
    Play(PlayArgs),
    /// Record topics into a new bag folder (MCAP, profile ros2, + metadata.yaml) until
    /// Ctrl-C, SIGTERM or --duration.
    Record(RecordArgs),
}

#[derive(Args, Debug)]
pub struct RecordArgs {
    pub outdir: PathBuf,
    /// Topics, each optionally `TOPIC:pkg/msg/Type` (over DDS the type is discovered).
    pub topics: Vec<String>,
    #[arg(long, default_value = "dds", value_parser = parse_backend)]
    pub transport: Backend,
    #[arg(long, default_value = "zstd")]
    pub compression: BagCompression,
    /// Start a new file past this many MB.
    #[arg(long, default_value_t = 0)]
    pub split_size: u64,
    /// Start a new file past this many seconds.
    #[arg(long, default_value_t = 0.0)]
    pub split_duration: f64,
    /// Stop after this many seconds (default: until Ctrl-C / SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    #[arg(long, default_value = "reliable")]
    pub qos: String,
}

#[derive(Args, Debug)]
pub struct PlayArgs {
    pub bag: PathBuf,
    #[arg(long, default_value_t = 1.0)]
    pub rate: f64,
    #[arg(long = "loop")]
    pub looped: bool,
    /// Skip this many seconds from the bag's start.
    #[arg(long, default_value_t = 0.0)]
    pub start_offset: f64,
    /// Play only this many seconds (after the offset).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Play only these topics.
    #[arg(long, num_args = 1..)]
    pub topics: Vec<String>,
    /// Rename topics: FROM:=TO (repeatable).
    #[arg(long, num_args = 1..)]
    pub remap: Vec<String>,
    /// Publish rosgraph_msgs/Clock on /clock with the bag's time.
    #[arg(long)]
    pub clock: bool,
    #[arg(long, default_value = "dds", value_parser = parse_backend)]
    pub transport: Backend,
    /// Wait up to this many seconds for subscribers before starting.
    #[arg(long, default_value_t = 1.0)]
    pub wait: f64,
}

/// A type-erased publisher: decodes CDR bytes into the topic's type and publishes.
type RawPublish = Box<dyn Fn(&[u8]) -> Result<()>>;

fn typed_publisher<T: RosMessage>(node: &tjy_graph::Node, topic: &str) -> Result<RawPublish> {
    let p = node.publisher::<T>(topic, Qos::reliable(100))?;
    Ok(Box::new(move |cdr: &[u8]| {
        let m = T::from_cdr(cdr).map_err(|e| anyhow::anyhow!("{e}"))?;
        p.publish(m)?;
        Ok(())
    }))
}

fn play(a: PlayArgs) -> Result<()> {
    install_stop_handler();
    let files = tjy_graph::bag::read::bag_files(&a.bag)?;
    let mut msgs = Vec::new();
    let mut types = std::collections::BTreeMap::new();
    for f in &files {
        let scan = tjy_graph::bag::scan_file(f)?;
        for r in &scan.damage.regions {
            eprintln!("tjy bag play: damaged: {r}");
        }
        for (ch, m) in scan.messages.iter() {
            if let Some((enc, schema)) = scan.topic_type(*ch) {
                types.entry(m.topic.clone()).or_insert((enc.to_string(), schema.name.clone()));
            }
        }
        msgs.extend(scan.messages.into_iter().map(|(_, m)| m));
    }
    if msgs.is_empty() {
        bail!("{}: no readable messages", a.bag.display());
    }
    msgs.sort_by_key(|m| m.log_time_ns);
    let remap: std::collections::HashMap<String, String> = a
        .remap
        .iter()
        .map(|r| {
            r.split_once(":=")
                .map(|(f, t)| (f.to_string(), t.to_string()))
                .with_context(|| format!("--remap {r}: expected FROM:=TO"))
        })
        .collect::<Result<_>>()?;
    let ctx = GraphContext::with_backend(a.transport);
    let node = ctx.node("tjy_bag_play").build()?;
    let mut pubs: std::collections::HashMap<String, RawPublish> = std::collections::HashMap::new();
    for (topic, (enc, ty)) in &types {
        if !a.topics.is_empty() && !a.topics.contains(topic) {
            continue;
        }
        if enc != "cdr" {
            eprintln!("tjy bag play: skipping {topic}: message encoding {enc}, not cdr");
            continue;
        }
        let Some(entry) = tjy_msgs::registry::by_name(ty) else {
            eprintln!("tjy bag play: skipping {topic}: type {ty} is not one tjy publishes yet");
            continue;
        };
        let out = remap.get(topic).cloned().unwrap_or_else(|| topic.clone());
        macro_rules! typed {
            ($($t:ty),*) => {
                match entry.descriptor.ros_name().as_str() {
                    $(n if n == <$t as RosMessage>::DESCRIPTOR.ros_name() => typed_publisher::<$t>(&node, &out)?,)*
                    other => { eprintln!("tjy bag play: skipping {topic}: {other} not playable yet"); continue; }
                }
            };
        }
        use tjy_msgs::*;
        let p = known_types!(typed);
        pubs.insert(topic.clone(), p);
    }
    let clock = if a.clock { Some(node.publisher::<tjy_msgs::Clock>("/clock", Qos::reliable(10))?) } else { None };
    std::thread::sleep(Duration::from_secs_f64(a.wait));
    let bag_start = msgs[0].log_time_ns;
    let from = bag_start + (a.start_offset * 1e9) as u64;
    let until = a.duration.map(|d| from + (d * 1e9) as u64);
    let mut played = 0u64;
    loop {
        let start = Instant::now();
        for m in msgs.iter().filter(|m| m.log_time_ns >= from && until.is_none_or(|u| m.log_time_ns <= u)) {
            if STOP.load(Ordering::SeqCst) {
                break;
            }
            let Some(p) = pubs.get(&m.topic) else { continue };
            // Scheduled against the start of playback: no drift accumulates.
            let due = Duration::from_secs_f64((m.log_time_ns - from) as f64 / 1e9 / a.rate.max(1e-9));
            if let Some(w) = due.checked_sub(start.elapsed()) {
                std::thread::sleep(w);
            }
            if let Some(c) = &clock {
                c.publish(tjy_msgs::Clock { clock: tjy_msgs::Time::from_nanos(m.log_time_ns as i64) })?;
            }
            if let Err(e) = p(&m.data) {
                eprintln!("tjy bag play: {}: {e}", m.topic);
                continue;
            }
            played += 1;
        }
        if !a.looped || STOP.load(Ordering::SeqCst) {
            break;
        }
    }
    // Reliable writers must stay until the last samples are acknowledged.
    std::thread::sleep(Duration::from_millis(500));
    eprintln!("tjy bag play: {played} messages");
    Ok(())
}

/// Ctrl-C and SIGTERM set `STOP`, so recording and playback end cleanly.
fn install_stop_handler() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// One recorded sample: topic, type, receive time, CDR with header.
type Recorded = (String, &'static MsgDescriptor, u64, Vec<u8>);

fn subscribe_loop<T: RosMessage>(
    ctx: GraphContext,
    topic: String,
    qos: Qos,
    tx: mpsc::Sender<Recorded>,
    ready: mpsc::Sender<Result<(), String>>,
) {
    let node = match ctx.node(&format!("tjy_record_{}", topic.replace('/', "_").trim_start_matches('_'))).build() {
        Ok(n) => n,
        Err(e) => return drop(ready.send(Err(e.to_string()))),
    };
    let mut sub = match node.subscriber::<T>(&topic, qos) {
        Ok(s) => s,
        Err(e) => return drop(ready.send(Err(e.to_string()))),
    };
    let _ = ready.send(Ok(()));
    while !STOP.load(Ordering::SeqCst) {
        match sub.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(s)) => {
                let t = wall_ns() as u64;
                let cdr = s.into_owned().to_cdr();
                if tx.send((topic.clone(), T::DESCRIPTOR, t, cdr)).is_err() {
                    return;
                }
            }
            Ok(None) => {}
            Err(e) => {
                tracing::error!("record {topic}: {e}");
                return;
            }
        }
    }
}

fn discover_type(ctx: &GraphContext, topic: &str) -> Result<String> {
    let dds_name = format!("rt{topic}");
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        for t in ctx.dds()?.participant().discovered_topics() {
            if t.topic_name() == &dds_name {
                return Ok(t.type_name().clone());
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    bail!("type of {topic} not discovered within 5 s: give it as {topic}:pkg/msg/Type")
}

fn record(a: RecordArgs) -> Result<()> {
    if a.topics.is_empty() {
        bail!("name at least one topic to record");
    }
    install_stop_handler();
    let qos = crate::topic::QosArgs { qos: a.qos.clone(), depth: 100 }.qos()?;
    let ctx = GraphContext::with_backend(a.transport);
    let opts = BagOptions {
        compression: a.compression,
        split_bytes: a.split_size << 20,
        split_ns: (a.split_duration * 1e9) as u64,
        ..BagOptions::default()
    };
    let mut writer = BagWriter::create(&a.outdir, opts)?;
    let (tx, rx) = mpsc::channel::<Recorded>();
    let mut handles = Vec::new();
    for spec in &a.topics {
        let (topic, ty) = match spec.split_once(':') {
            Some((t, ty)) => (t.to_string(), ty.to_string()),
            None if a.transport == Backend::Dds => (spec.clone(), discover_type(&ctx, spec)?),
            None => bail!("give the type of {spec} as {spec}:pkg/msg/Type (only DDS discovers types)"),
        };
        let entry =
            tjy_msgs::registry::by_name(&ty).with_context(|| format!("{topic}: type {ty} is not one tjy knows"))?;
        let (c, t, tx2) = (ctx.clone(), topic.clone(), tx.clone());
        let (rtx, rrx) = mpsc::channel();
        macro_rules! spawn_typed {
            ($($ty:ty),*) => {
                match entry.descriptor.ros_name().as_str() {
                    $(n if n == <$ty as RosMessage>::DESCRIPTOR.ros_name() => std::thread::spawn(move || subscribe_loop::<$ty>(c, t, qos, tx2, rtx)),)*
                    other => bail!("{topic}: recording {other} is not supported yet"),
                }
            };
        }
        use tjy_msgs::*;
        handles.push(known_types!(spawn_typed));
        rrx.recv().context("subscriber thread ended")?.map_err(anyhow::Error::msg)?;
    }
    drop(tx);
    eprintln!("tjy bag record: recording {} topic(s) into {}", a.topics.len(), a.outdir.display());
    let started = Instant::now();
    let mut last_flush = Instant::now();
    let mut count = 0u64;
    loop {
        if STOP.load(Ordering::SeqCst) || a.duration.is_some_and(|d| started.elapsed().as_secs_f64() >= d) {
            break;
        }
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok((topic, d, t, cdr)) => {
                writer.write(&topic, d, t, &cdr)?;
                count += 1;
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
        // A chunk is closed at least every second of wall time, so a killed recorder
        // loses no more than that.
        if last_flush.elapsed() >= Duration::from_secs(1) {
            writer.flush()?;
            last_flush = Instant::now();
        }
    }
    STOP.store(true, Ordering::SeqCst);
    while let Ok((topic, d, t, cdr)) = rx.try_recv() {
        writer.write(&topic, d, t, &cdr)?;
        count += 1;
    }
    for h in handles {
        let _ = h.join();
    }
    let dir = writer.finish()?;
    eprintln!("tjy bag record: {count} messages in {}", dir.display());
    Ok(())
}

#[derive(Args, Debug)]
pub struct InfoArgs {
    pub bag: PathBuf,
    #[arg(long)]
    pub json: bool,
    /// Read every record even when the bag has a summary (finds damaged chunks).
    #[arg(long)]
    pub scan: bool,
}

pub fn run(c: BagCommand) -> Result<()> {
    match c {
        BagCommand::Record(a) => record(a),
        BagCommand::Play(a) => play(a),
        BagCommand::Info(a) => {
            let info = match tjy_graph::bag::info(&a.bag, a.scan) {
                Ok(i) => i,
                Err(e) => {
                    eprintln!("tjy bag info: {e}");
                    std::process::exit(1);
                }
            };
            if a.json {
                println!("{}", serde_json::to_string(&info)?);
            } else {
                println!("bag:         {}", info.path);
                println!("files:       {}", info.files.join(", "));
                println!("size:        {} bytes", info.bytes);
                println!("duration:    {:.3} s", info.duration_ns as f64 / 1e9);
                println!("messages:    {}", info.message_count);
                println!("compression: {}", info.compression);
                println!("read from:   {}", info.source);
                for t in &info.topics {
                    println!("  {:<40} {:<40} {:>8} msgs  {}", t.name, t.type_name, t.message_count, t.encoding);
                }
                if !info.damaged.is_empty() {
                    println!(
                        "damaged:     {} region(s), {} chunk(s) skipped, {} bytes unreadable{}",
                        info.damaged.regions.len(),
                        info.damaged.skipped_chunks,
                        info.damaged.unreadable_bytes,
                        if info.damaged.truncated { ", truncated" } else { "" }
                    );
                    for r in &info.damaged.regions {
                        println!("  {r}");
                    }
                }
            }
            Ok(())
        }
    }
}
