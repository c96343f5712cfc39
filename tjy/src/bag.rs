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
use tjy_graph::launch::{BagPlay, NodeKind, RunError, Stop};
use tjy_graph::{Backend, GraphContext, Node, Qos};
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
            Clock,
            StringMsg,
            RegistrationReport,
            LabeledMesh,
            AssetArray,
            LaneArray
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
    /// Convert a ROS 1 bag (`.bag`, format 2.0; chunks none, bz2 or lz4) into a new ROS 2
    /// bag folder (MCAP + metadata.yaml): every message rewritten as CDR along the
    /// definition the bag carries (`Header.seq` dropped), with its record time.
    Convert(ConvertArgs),
}

#[derive(Args, Debug)]
pub struct ConvertArgs {
    /// The ROS 1 bag.
    pub src: PathBuf,
    /// The new bag folder (must not exist).
    pub dst: PathBuf,
    /// Only these topics (repeatable; default: all).
    #[arg(long = "topic")]
    pub topics: Vec<String>,
    /// Count and skip messages that do not match their definition (and topics whose
    /// definition cannot be read) instead of stopping at the first.
    #[arg(long)]
    pub skip_malformed: bool,
    /// Chunk compression of the output: zstd, lz4 or none.
    #[arg(long, default_value = "zstd")]
    pub compression: BagCompression,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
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
    /// Wait up to this many seconds for every topic to have a subscriber (or those of
    /// `--expect`) before starting.
    #[arg(long, default_value_t = 1.0)]
    pub wait: f64,
    /// Wait (up to `--wait`) until TOPIC has N subscribers that get every message (over
    /// DDS: matched on its chunk topic too), instead of one: TOPIC=N, repeatable. With
    /// any given, topics not named are not waited for. `tjy launch` passes the graph's
    /// subscriber counts this way.
    #[arg(long, value_name = "TOPIC=N")]
    pub expect: Vec<String>,
    /// After the last message, stay until stopped (SIGTERM / Ctrl-C). Over iceoryx2 a
    /// sample lives in the player's memory: a subscriber too busy to have connected yet
    /// loses what was sent if the player leaves first.
    #[arg(long)]
    pub linger: bool,
    /// Print a JSON summary on stdout at the end: messages played and the send error
    /// (send time minus scheduled time) percentiles.
    #[arg(long)]
    pub json: bool,
    /// Spin instead of sleeping for the last this-many microseconds before each send
    /// (sleep wake-ups are late by tens of microseconds, more on a busy host).
    #[arg(long, default_value_t = 300)]
    pub spin_us: u64,
    /// Run the sending thread under SCHED_FIFO (needs root or CAP_SYS_NICE), so that a
    /// busy host cannot delay its wake-ups; falls back to normal scheduling with a
    /// warning. The bag is still read by a normally scheduled thread.
    #[arg(long)]
    pub realtime: bool,
}

/// Put the calling thread under SCHED_FIFO (`on`) or back under normal scheduling.
pub fn set_realtime(on: bool) -> std::io::Result<()> {
    let (policy, prio) = if on { (libc::SCHED_FIFO, 10) } else { (libc::SCHED_OTHER, 0) };
    let param = libc::sched_param { sched_priority: prio };
    // SAFETY: sched_setscheduler reads one sched_param from this stack frame; pid 0 is
    // the calling thread.
    if unsafe { libc::sched_setscheduler(0, policy, &param) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// `CLOCK_MONOTONIC` in nanoseconds: one clock for every process on the host, so a
/// subscriber in another process can check the player's schedule.
pub fn mono_ns() -> i64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec, which lives on this stack frame.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as i64 * 1_000_000_000 + ts.tv_nsec as i64
}

/// Wait until `due` (monotonic ns): sleep while far, spin for the last `spin_ns`. Returns
/// the time it returned at (early only when stopping).
fn wait_until(due: i64, spin_ns: i64, stop: &Stop) -> i64 {
    loop {
        let now = mono_ns();
        if now >= due || stop.is_stopped() {
            return now;
        }
        let left = due - now;
        if left > spin_ns {
            // In slices, so that Ctrl-C ends a long gap promptly.
            std::thread::sleep(Duration::from_nanos((left - spin_ns).min(100_000_000) as u64));
        } else {
            std::hint::spin_loop();
        }
    }
}

/// Publishes one topic's CDR bytes. The message is decoded (and, for clouds over shared
/// memory, copied into the loaned sample) first; then `at_due` is called, which returns
/// when the message is due, and the send follows at once.
type RawPublish = Box<dyn Fn(&[u8], &mut dyn FnMut()) -> Result<()>>;

struct TopicOut {
    publish: RawPublish,
    subscribers: Box<dyn Fn() -> usize>,
    /// Subscribers that get every message (`Publisher::full_subscriber_count`).
    full_subscribers: Box<dyn Fn() -> usize>,
    /// Wait until the subscribers have everything sent (DDS acknowledgements), up to the
    /// given time; whether they did.
    drain: Box<dyn Fn(Duration) -> bool>,
}

/// `--expect TOPIC=N` arguments.
fn parse_expect(args: &[String]) -> Result<std::collections::BTreeMap<String, usize>> {
    args.iter()
        .map(|a| {
            let (t, n) = a.rsplit_once('=').with_context(|| format!("--expect {a}: TOPIC=N expected"))?;
            let n: usize = n.parse().with_context(|| format!("--expect {a}: '{n}' is not a count"))?;
            Ok((t.to_string(), n))
        })
        .collect()
}

/// QoS a played topic is offered with: reliable, and transient local for latched topics
/// (`/tf_static`), as their recorders offered them, so late and transient-local
/// subscribers (every tf listener) are matched and get them.
fn play_qos(topic: &str) -> Qos {
    if topic == "/tf_static" || topic.ends_with("/tf_static") {
        Qos::transient_local(100)
    } else {
        Qos::reliable(100)
    }
}

fn typed_publisher<T: RosMessage>(node: &tjy_graph::Node, topic: &str) -> Result<TopicOut> {
    let p = std::rc::Rc::new(node.publisher::<T>(topic, play_qos(topic))?);
    let q = p.clone();
    Ok(TopicOut {
        // The recorded bytes as they are (as `ros2 bag play` does): a corrupt message
        // reaches the subscribers, which count and skip it.
        publish: Box::new(move |cdr: &[u8], at_due: &mut dyn FnMut()| {
            at_due();
            p.publish_cdr(cdr)?;
            Ok(())
        }),
        subscribers: Box::new({
            let q = q.clone();
            move || q.subscriber_count()
        }),
        full_subscribers: Box::new({
            let q = q.clone();
            move || q.full_subscriber_count()
        }),
        drain: Box::new(move |t| q.wait_for_acks(t)),
    })
}

/// PointCloud2 without decoding its points: the point bytes go from the bag straight
/// into the transport's buffer (over iceoryx2 the shared-memory sample itself).
fn cloud_publisher(node: &tjy_graph::Node, topic: &str) -> Result<TopicOut> {
    let p = std::rc::Rc::new(node.publisher::<tjy_msgs::PointCloud2>(topic, play_qos(topic))?);
    let q = p.clone();
    let shm = p.backend() == Backend::Iceoryx2;
    Ok(TopicOut {
        publish: Box::new(move |cdr: &[u8], at_due: &mut dyn FnMut()| {
            let parts = tjy_graph::bag::cloud_parts(cdr)
                .ok()
                .filter(|(meta, points)| tjy_msgs::PointCloud2View::new(meta, points).is_ok());
            let Some((meta, points)) = parts else {
                // Not a consistent cloud: sent as recorded, for the subscribers to reject.
                at_due();
                p.publish_cdr(cdr)?;
                return Ok(());
            };
            if shm && tjy_msgs::shm::ShmCloudMeta::from_cloud(&meta).is_err() {
                // Metadata too large for the shared-memory header: the transport sends
                // such clouds as CDR.
                let m = tjy_msgs::PointCloud2 { data: points.to_vec(), ..meta };
                at_due();
                p.publish(m)?;
                return Ok(());
            }
            p.publish_cloud_with(&meta, |buf| {
                buf.copy_from_slice(points);
                at_due();
            })?;
            Ok(())
        }),
        subscribers: Box::new({
            let q = q.clone();
            move || q.subscriber_count()
        }),
        full_subscribers: Box::new({
            let q = q.clone();
            move || q.full_subscriber_count()
        }),
        drain: Box::new(move |t| q.wait_for_acks(t)),
    })
}

/// Messages read ahead of the player by another thread, bounded by count and bytes.
struct Prefetch {
    state: std::sync::Mutex<PrefetchState>,
    cv: std::sync::Condvar,
    /// The player's stop.
    halt: Stop,
}

#[derive(Default)]
struct PrefetchState {
    q: std::collections::VecDeque<tjy_graph::bag::StreamMessage>,
    bytes: usize,
    done: bool,
    stop: bool,
}

const PREFETCH_MESSAGES: usize = 4096;
const PREFETCH_BYTES: usize = 256 << 20;

impl Prefetch {
    fn new(halt: Stop) -> Self {
        Self { state: std::sync::Mutex::new(PrefetchState::default()), cv: std::sync::Condvar::new(), halt }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, PrefetchState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queue a message; false when the player has stopped.
    fn push(&self, m: tjy_graph::bag::StreamMessage) -> bool {
        let mut s = self.lock();
        while !s.stop && (s.q.len() >= PREFETCH_MESSAGES || (s.bytes >= PREFETCH_BYTES && !s.q.is_empty())) {
            s = self.cv.wait(s).unwrap_or_else(|e| e.into_inner());
        }
        if s.stop {
            return false;
        }
        s.bytes += m.data.len();
        s.q.push_back(m);
        self.cv.notify_all();
        true
    }

    fn pop(&self) -> Option<tjy_graph::bag::StreamMessage> {
        let mut s = self.lock();
        loop {
            if let Some(m) = s.q.pop_front() {
                s.bytes -= m.data.len();
                self.cv.notify_all();
                return Some(m);
            }
            if s.done || s.stop || self.halt.is_stopped() {
                return None;
            }
            s = self.cv.wait_timeout(s, Duration::from_millis(100)).unwrap_or_else(|e| e.into_inner()).0;
        }
    }

    /// Wait until the first message is queued (or there is none).
    fn wait_ready(&self) {
        let mut s = self.lock();
        while s.q.is_empty() && !s.done && !s.stop && !self.halt.is_stopped() {
            s = self.cv.wait_timeout(s, Duration::from_millis(100)).unwrap_or_else(|e| e.into_inner()).0;
        }
    }

    fn set(&self, f: impl FnOnce(&mut PrefetchState)) {
        f(&mut self.lock());
        self.cv.notify_all();
    }
}

fn percentile_us(sorted_ns: &[i64], p: f64) -> f64 {
    if sorted_ns.is_empty() {
        return f64::NAN;
    }
    sorted_ns[((sorted_ns.len() - 1) as f64 * p).round() as usize] as f64 / 1e3
}

/// How far ahead of its due time a message is handed to its topic's sender thread, so
/// that a large one is decoded (a cloud: copied into its sample) before it is due.
const ROUTE_AHEAD_NS: i64 = 300_000_000;

/// A message for a sender thread, with its due time (monotonic ns).
struct Job {
    msg: tjy_graph::bag::StreamMessage,
    due: i64,
}

/// What one sender thread did.
#[derive(Default)]
struct Sent {
    played: u64,
    failed: u64,
    errors_ns: Vec<i64>,
}

struct Sender {
    tx: mpsc::Sender<Job>,
    matched: std::sync::Arc<AtomicBool>,
    handle: std::thread::JoinHandle<Sent>,
}

/// Settings every sender thread shares.
#[derive(Clone)]
struct SenderSetup {
    ctx: GraphContext,
    /// Subscribers to wait for per (output) topic; empty: one on every topic.
    expect: std::sync::Arc<std::collections::BTreeMap<String, usize>>,
    /// Keep the publishers after the last message until stopped (`--linger`).
    linger: bool,
    spin_ns: i64,
    realtime: bool,
    go: std::sync::Arc<AtomicBool>,
    stop: Stop,
}

/// One thread per topic: it creates the topic's publisher, then for each job decodes
/// (and for a cloud, copies it into the transport's buffer), waits until it is due and
/// sends. A 16 MB cloud being prepared thus never delays another topic's messages.
fn spawn_sender(setup: &SenderSetup, index: usize, topic: String, out: String, type_name: String) -> Result<Sender> {
    let (tx, rx) = mpsc::channel::<Job>();
    let (rtx, rrx) = mpsc::channel::<Result<(), String>>();
    let matched = std::sync::Arc::new(AtomicBool::new(false));
    let (s, m) = (setup.clone(), matched.clone());
    let handle = std::thread::Builder::new()
        .name(format!("play {topic}"))
        .spawn(move || {
            let built = (|| -> Result<TopicOut> {
                let node = s.ctx.node(&format!("tjy_bag_play_{index}")).build()?;
                if type_name == <tjy_msgs::PointCloud2 as RosMessage>::DESCRIPTOR.ros_name() {
                    return cloud_publisher(&node, &out);
                }
                macro_rules! typed {
                    ($($t:ty),*) => {
                        match type_name.as_str() {
                            $(n if n == <$t as RosMessage>::DESCRIPTOR.ros_name() => typed_publisher::<$t>(&node, &out),)*
                            other => bail!("{other} not playable yet"),
                        }
                    };
                }
                use tjy_msgs::*;
                known_types!(typed)
            })();
            let p = match built {
                Ok(p) => p,
                Err(e) => {
                    let _ = rtx.send(Err(format!("{topic}: {e:#}")));
                    return Sent::default();
                }
            };
            let _ = rtx.send(Ok(()));
            while !s.go.load(Ordering::SeqCst) && !s.stop.is_stopped() {
                let ok = if s.expect.is_empty() {
                    (p.subscribers)() > 0
                } else {
                    (p.full_subscribers)() >= s.expect.get(&out).copied().unwrap_or(0)
                };
                m.store(ok, Ordering::SeqCst);
                std::thread::sleep(Duration::from_millis(5));
            }
            if s.realtime {
                let _ = set_realtime(true);
            }
            let mut sent = Sent::default();
            for job in rx {
                if s.stop.is_stopped() {
                    break;
                }
                let mut sent_at = None;
                let mut at_due = || {
                    if sent_at.is_none() {
                        sent_at = Some(wait_until(job.due, s.spin_ns, &s.stop));
                    }
                };
                match (p.publish)(&job.msg.data, &mut at_due) {
                    Ok(()) => {
                        sent.played += 1;
                        if let Some(t) = sent_at {
                            sent.errors_ns.push(t - job.due);
                        }
                    }
                    Err(e) => {
                        sent.failed += 1;
                        eprintln!("tjy bag play: {}: {e:#}", job.msg.topic);
                    }
                }
            }
            // Reliable writers must stay until the last samples are acknowledged (a
            // subscriber busy computing takes a while to fetch a burst of large clouds).
            if !(p.drain)(Duration::from_secs(30)) {
                eprintln!("tjy bag play: {topic}: not every subscriber acknowledged the last messages within 30 s");
            }
            std::thread::sleep(Duration::from_millis(200));
            // The publisher (and over iceoryx2 its samples) stays until the player stops.
            while s.linger && !s.stop.sleep(Duration::from_millis(100)) {}
            sent
        })
        .context("starting a sender thread")?;
    rrx.recv().context("sender thread ended")?.map_err(anyhow::Error::msg)?;
    Ok(Sender { tx, matched, handle })
}

/// Plays `a.bag` into `ctx` until it ends (or loops until) `stop`.
pub fn play_with(a: PlayArgs, ctx: GraphContext, stop: Stop) -> Result<()> {
    if !(a.rate > 0.0 && a.rate.is_finite()) {
        bail!("--rate must be a positive number");
    }
    // Streamed: only the summary (or, without one, a first walk that keeps nothing) is
    // read up front; messages are read ahead of the schedule in bounded memory.
    let bag = tjy_graph::bag::BagReader::open(&a.bag)?;
    for r in &bag.damage().regions {
        eprintln!("tjy bag play: damaged: {r}");
    }
    if bag.message_count() == 0 {
        bail!("{}: no readable messages", a.bag.display());
    }
    let remap: std::collections::HashMap<String, String> = a
        .remap
        .iter()
        .map(|r| {
            r.split_once(":=")
                .map(|(f, t)| (f.to_string(), t.to_string()))
                .with_context(|| format!("--remap {r}: expected FROM:=TO"))
        })
        .collect::<Result<_>>()?;
    let setup = SenderSetup {
        ctx: ctx.clone(),
        expect: std::sync::Arc::new(parse_expect(&a.expect)?),
        linger: a.linger,
        spin_ns: (a.spin_us * 1000) as i64,
        realtime: a.realtime,
        go: std::sync::Arc::new(AtomicBool::new(false)),
        stop: stop.clone(),
    };
    let mut senders: std::collections::HashMap<String, Sender> = std::collections::HashMap::new();
    for t in bag.topics() {
        let (topic, enc, ty) = (&t.name, &t.encoding, &t.type_name);
        if t.message_count == 0 || (!a.topics.is_empty() && !a.topics.contains(topic)) {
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
        let s = spawn_sender(&setup, senders.len(), topic.clone(), out, entry.descriptor.ros_name())?;
        senders.insert(topic.clone(), s);
    }
    let clock = if a.clock {
        let node = ctx.node("tjy_bag_play").build()?;
        Some(node.publisher::<tjy_msgs::Clock>("/clock", Qos::reliable(10))?)
    } else {
        None
    };
    // Start as soon as every topic has a subscriber, or after `wait` seconds regardless.
    let deadline = Instant::now() + Duration::from_secs_f64(a.wait.max(0.0));
    while Instant::now() < deadline && !senders.values().all(|s| s.matched.load(Ordering::SeqCst)) && !stop.is_stopped()
    {
        std::thread::sleep(Duration::from_millis(10));
    }
    setup.go.store(true, Ordering::SeqCst);
    let mut realtime = false;
    if a.realtime {
        match set_realtime(true) {
            Ok(()) => realtime = true,
            Err(e) => eprintln!("tjy bag play: --realtime: {e}; playing with normal scheduling"),
        }
    }
    // SAFETY: prctl(PR_SET_TIMERSLACK) only changes this thread's timer slack (1 ns
    // instead of the default 50 µs), so sleeps end when asked. Threads started later
    // inherit it.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) };
    let bag_start = bag.start_ns();
    let from = bag_start + (a.start_offset.max(0.0) * 1e9) as u64;
    let until = a.duration.map(|d| from + (d.max(0.0) * 1e9) as u64);
    let playable: std::collections::HashSet<String> = senders.keys().cloned().collect();
    let spin_ns = setup.spin_ns;
    let mut loops = 0u64;
    let mut first_start = None;
    let mut read_any = false;
    let mut next_start: Option<i64> = None;
    let (mut starved, mut min_slack) = (0u64, i64::MAX);
    loop {
        loops += 1;
        let pf = std::sync::Arc::new(Prefetch::new(stop.clone()));
        let reader = {
            let (pf, bag, playable) = (pf.clone(), bag.clone(), playable.clone());
            std::thread::spawn(move || {
                if realtime {
                    // Threads inherit the creator's policy: the reader runs normally.
                    let _ = set_realtime(false);
                }
                let mut stream = bag.messages().log_time_ordered(1024, 64 << 20);
                let mut seen = 0u64;
                while let Some(m) = stream.next() {
                    seen += 1;
                    for r in stream.inner_mut().new_damage() {
                        eprintln!("tjy bag play: damaged: {r}");
                    }
                    if m.log_time_ns < from || until.is_some_and(|u| m.log_time_ns > u) {
                        if until.is_some_and(|u| m.log_time_ns > u + 10_000_000_000) {
                            break; // far past the end of the window: stop reading
                        }
                        continue;
                    }
                    if !playable.contains(&*m.topic) {
                        continue;
                    }
                    if !pf.push(m) {
                        break;
                    }
                }
                for r in stream.inner_mut().new_damage() {
                    eprintln!("tjy bag play: damaged: {r}");
                }
                pf.set(|s| s.done = true);
                seen
            })
        };
        pf.wait_ready();
        // Scheduled against the start of playback: no drift accumulates. A further loop
        // starts when the previous one's last message was due.
        // The first message is due a little after now, so that it too is prepared ahead.
        let start = next_start.map_or_else(|| mono_ns() + ROUTE_AHEAD_NS, |n| n.max(mono_ns()));
        first_start.get_or_insert(start);
        let mut last_due = start;
        while let Some(m) = pf.pop() {
            if stop.is_stopped() {
                break;
            }
            let Some(s) = senders.get(&*m.topic) else { continue };
            let due = start + ((m.log_time_ns - from) as f64 / a.rate) as i64;
            last_due = due;
            // A message the read-ahead delivers after it was due starves every topic.
            let slack = due - mono_ns();
            if slack < 0 {
                starved += 1;
            }
            min_slack = min_slack.min(slack);
            if let Some(c) = &clock {
                // /clock is published here, at each message's due time; the message
                // itself goes to its sender thread ahead of time.
                wait_until(due - ROUTE_AHEAD_NS, 0, &stop);
                let t = m.log_time_ns;
                let job = Job { msg: m, due };
                if s.tx.send(job).is_err() {
                    break;
                }
                wait_until(due, spin_ns, &stop);
                if let Err(e) = c.publish(tjy_msgs::Clock { clock: tjy_msgs::Time::from_nanos(t as i64) }) {
                    eprintln!("tjy bag play: /clock: {e}");
                }
                continue;
            }
            wait_until(due - ROUTE_AHEAD_NS, 0, &stop);
            if s.tx.send(Job { msg: m, due }).is_err() {
                break;
            }
        }
        pf.set(|s| s.stop = true);
        read_any |= reader.join().map_err(|_| anyhow::anyhow!("bag reader thread panicked"))? > 0;
        next_start = Some(last_due);
        if !a.looped || stop.is_stopped() || !read_any {
            break;
        }
    }
    if a.linger && !stop.is_stopped() {
        eprintln!("tjy bag play: played; staying until stopped (--linger)");
    }
    let mut total = Sent::default();
    for (topic, s) in senders {
        drop(s.tx);
        let r = s.handle.join().map_err(|_| anyhow::anyhow!("sender thread of {topic} panicked"))?;
        total.played += r.played;
        total.failed += r.failed;
        total.errors_ns.extend(r.errors_ns);
    }
    if !read_any {
        bail!("{}: no readable messages", a.bag.display());
    }
    let (played, failed, mut errors_ns) = (total.played, total.failed, total.errors_ns);
    eprintln!("tjy bag play: {played} messages");
    if a.json {
        errors_ns.sort_unstable();
        let late_2ms = errors_ns.iter().filter(|e| **e > 2_000_000).count();
        println!(
            "{}",
            serde_json::json!({
                "messages": played, "failed": failed, "loops": loops, "rate": a.rate,
                "transport": a.transport.to_string(), "realtime": realtime, "spin_us": a.spin_us,
                "start_mono_ns": first_start, "from_ns": from,
                "send_error_us": {
                    "p50": percentile_us(&errors_ns, 0.5), "p99": percentile_us(&errors_ns, 0.99),
                    "max": errors_ns.last().map(|e| *e as f64 / 1e3), "min": errors_ns.first().map(|e| *e as f64 / 1e3),
                },
                "late_over_2ms": late_2ms,
                "read_ahead_late": starved, "read_ahead_min_slack_ms": if min_slack == i64::MAX { None } else { Some(min_slack as f64 / 1e6) },
                "send_time": "after the message was decoded (clouds: copied into the transport's buffer), just before the transport's send",
            })
        );
    }
    Ok(())
}

/// One recorded sample: topic, type, receive time, CDR with header.
type Recorded = (String, &'static MsgDescriptor, u64, Vec<u8>);

fn subscribe_loop<T: RosMessage>(
    ctx: GraphContext,
    topic: String,
    qos: Qos,
    halt: Stop,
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
    while !halt.is_stopped() {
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

/// Records `a.topics` from `ctx` into `a.outdir` until `stop` (or `a.duration`).
pub fn record_with(a: RecordArgs, ctx: GraphContext, stop: Stop) -> Result<()> {
    if a.topics.is_empty() {
        bail!("name at least one topic to record");
    }
    // The subscriber threads stop after the main loop, which drains what they sent.
    let halt = Stop::new();
    let qos = crate::topic::QosArgs { qos: a.qos.clone(), depth: 100 }.qos()?;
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
        let (c, t, tx2, h) = (ctx.clone(), topic.clone(), tx.clone(), halt.clone());
        let (rtx, rrx) = mpsc::channel();
        macro_rules! spawn_typed {
            ($($ty:ty),*) => {
                match entry.descriptor.ros_name().as_str() {
                    $(n if n == <$ty as RosMessage>::DESCRIPTOR.ros_name() => std::thread::spawn(move || subscribe_loop::<$ty>(c, t, qos, h, tx2, rtx)),)*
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
        if stop.is_stopped() || a.duration.is_some_and(|d| started.elapsed().as_secs_f64() >= d) {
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
    halt.stop();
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
        BagCommand::Record(a) => {
            let ctx = GraphContext::with_backend(a.transport);
            record_with(a, ctx, Stop::from_signals())
        }
        BagCommand::Play(a) => {
            let ctx = GraphContext::with_backend(a.transport);
            play_with(a, ctx, Stop::from_signals())
        }
        BagCommand::Convert(a) => {
            let opts = tjy_graph::bag::from_ros1::ConvertOptions {
                topics: a.topics,
                skip_malformed: a.skip_malformed,
                bag: tjy_graph::bag::BagOptions { compression: a.compression, ..Default::default() },
            };
            let s = tjy_graph::bag::from_ros1::convert_ros1(&a.src, &a.dst, &opts).map_err(anyhow::Error::new)?;
            if a.json {
                println!("{}", serde_json::to_string(&s)?);
            } else {
                println!("{} → {}: {} messages, {} skipped", s.src.display(), s.dst.display(), s.messages, s.skipped);
                for (name, t) in &s.topics {
                    let latched = if t.latched { "  latched" } else { "" };
                    println!("  {name:<40} {:<40} {:>8} msgs{latched}", t.msgtype, t.messages);
                    if let Some(e) = &t.first_error {
                        println!("    {} skipped; first: {e}", t.skipped);
                    }
                }
            }
            if s.skipped > 0 {
                eprintln!("tjy bag convert: {} message(s) skipped (see the topics above)", s.skipped);
            }
            Ok(())
        }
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

fn zstd() -> String {
    "zstd".into()
}

/// The `bag_player` node: `tjy bag play` as a node, so a launch with `composition:
/// single_process` plays into its own process (inproc topics too). Its params are a
/// launch file's `bag_play` entry.
fn run_player(node: &Node, stop: &Stop) -> Result<(), RunError> {
    let p: BagPlay = node.config()?;
    let a = PlayArgs {
        bag: PathBuf::from(p.path),
        rate: p.rate,
        looped: p.looped,
        start_offset: p.start_offset_s,
        duration: None,
        topics: p.topics,
        remap: p.remap.iter().map(|(f, t)| format!("{f}:={t}")).collect(),
        clock: p.clock,
        transport: node.context().default_backend(),
        wait: p.wait_s.unwrap_or(1.0),
        expect: p.expect.iter().map(|(t, n)| format!("{t}={n}")).collect(),
        linger: p.linger,
        json: false,
        spin_us: 300,
        realtime: false,
    };
    play_with(a, node.context().clone(), stop.clone())
        .map_err(|e| format!("{}: {e:#}", node.fully_qualified_name()).into())
}

/// The `bag_player` node kind (the bag player of single-process launches).
pub fn player_kind() -> NodeKind {
    NodeKind::new::<BagPlay>("bag_player", "plays a bag into the graph (tjy bag play as a node)", run_player)
}

/// Params of the `bag_recorder` node: `tjy bag record` as a node.
#[derive(Debug, Clone, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RecorderParams {
    /// Output folder (must not exist yet).
    pub dir: PathBuf,
    /// Topics as `TOPIC:pkg/msg/Type`.
    pub topics: Vec<String>,
    /// zstd | lz4 | none
    #[serde(default = "zstd")]
    pub compression: String,
}

fn run_recorder(node: &Node, stop: &Stop) -> Result<(), RunError> {
    let p: RecorderParams = node.config()?;
    let name = node.fully_qualified_name();
    let compression = <BagCompression as std::str::FromStr>::from_str(&p.compression)
        .map_err(|e| format!("{name}: compression: {e}"))?;
    let a = RecordArgs {
        outdir: p.dir,
        topics: p.topics,
        transport: node.context().default_backend(),
        compression,
        split_size: 0,
        split_duration: 0.0,
        duration: None,
        qos: "reliable".into(),
    };
    record_with(a, node.context().clone(), stop.clone()).map_err(|e| format!("{name}: {e:#}").into())
}

/// The `bag_recorder` node kind (the recorder of single-process launches).
pub fn recorder_kind() -> NodeKind {
    NodeKind::new::<RecorderParams>(
        "bag_recorder",
        "records topics into a bag (tjy bag record as a node)",
        run_recorder,
    )
}
