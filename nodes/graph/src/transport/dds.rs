//! DDS transport over ros2-client / RustDDS: wire-compatible with ROS 2 and any DDS
//! (tested against Eclipse Cyclone DDS). ROS naming (`rt/...`,
//! `pkg::msg::dds_::Name_`), XCDR1 little-endian, ROS QoS profiles.
//!
//! We encode and decode CDR ourselves (tjy_msgs) and hand RustDDS ready bytes, so `data`
//! fields are one block copy and a malformed sample reaches us as an error to count
//! instead of vanishing inside the DDS stack.
//!
//! Large messages. RustDDS fragments any sample bigger than one datagram into fixed
//! 256-byte RTPS fragments: a 16 MB cloud becomes 62,500 fragments, and the per-fragment
//! bookkeeping (assembly, NACK bitmaps limited to 256 entries) makes it take ~220 ms and
//! collapse under loss. So a publisher sends a message whose encoding exceeds
//! `chunk_bytes` as `tjy_msgs/MessageChunk` samples on `<topic>/_chunks`, each small
//! enough to travel as one unfragmented DATA submessage on loopback (MTU 64 KiB), and our
//! subscribers reassemble them transparently. Plain ROS 2 subscribers see messages up to
//! `chunk_bytes` on the topic itself; set `chunk_bytes: 0` to send everything whole (for
//! a graph that must deliver big clouds to non-tjy ROS nodes).

use super::{
    check_message, note_copy, Body, CreateError, Event, Malformed, PublishError, RecvError, Sample, SampleInfo,
};
use crate::clock::wall_ns;
use crate::qos::{Durability as QDurability, Qos, Reliability as QReliability};
use ros2_client::{MessageTypeName, Name, NodeName, NodeOptions};
use rustdds::bytes::Bytes;
use rustdds::mio1::{Events, Interest, Poll, Token};
use rustdds::no_key::{DataReader, DataWriter, Decode, DefaultDecoder, DeserializerAdapter, SerializerAdapter};
use rustdds::policy::{Durability, History, Reliability, ResourceLimits};
use rustdds::{
    DataWriterStatus, DomainParticipant, DomainParticipantBuilder, QosPolicies, QosPolicyBuilder,
    RepresentationIdentifier, StatusEvented, GUID,
};
use std::collections::BTreeMap;
use std::marker::PhantomData;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tjy_msgs::cdr::{CdrError, CdrErrorKind, CdrWriter};
use tjy_msgs::{MessageChunk, RosMessage};

/// DDS settings of a graph.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdsConfig {
    pub domain_id: u16,
    /// Requested socket send/receive buffer size. A burst of one 16 MB cloud must fit in
    /// the receiver's buffer, so the default is 64 MiB; the kernel caps it at
    /// `net.core.rmem_max` / `wmem_max` (a warning says so at start-up).
    pub socket_buffer_bytes: usize,
    /// Messages whose CDR body is larger are sent as chunks of this size (0: never).
    pub chunk_bytes: usize,
    /// Largest message a subscriber will reassemble (guards against corrupt totals).
    pub max_message_bytes: usize,
    /// Talk over loopback only (ROS 2's `ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`, or the
    /// older `ROS_LOCALHOST_ONLY=1`). Besides keeping the graph on this host, loopback's
    /// 64 KiB MTU lets each chunk travel as one unfragmented datagram; over a 1500-byte
    /// interface RustDDS splits every sample into 256-byte fragments.
    pub localhost_only: bool,
}

impl Default for DdsConfig {
    fn default() -> Self {
        let localhost_only = std::env::var("ROS_AUTOMATIC_DISCOVERY_RANGE").is_ok_and(|v| v == "LOCALHOST")
            || std::env::var("ROS_LOCALHOST_ONLY").is_ok_and(|v| v == "1");
        Self {
            domain_id: 0,
            socket_buffer_bytes: 64 << 20,
            chunk_bytes: 60_000,
            max_message_bytes: 1 << 30,
            localhost_only,
        }
    }
}

/// One DDS domain participant per graph context, shared by its nodes.
#[derive(Clone)]
pub struct DdsContext {
    ros: ros2_client::Context,
    dp: DomainParticipant,
    publisher: rustdds::Publisher,
    subscriber: rustdds::Subscriber,
    config: DdsConfig,
    next_writer_id: Arc<Mutex<u64>>,
}

impl std::fmt::Debug for DdsContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "DdsContext(domain {})", self.config.domain_id)
    }
}

fn read_sysctl(name: &str) -> Option<usize> {
    std::fs::read_to_string(format!("/proc/sys/net/core/{name}")).ok()?.trim().parse().ok()
}

/// Warn when the kernel will silently cap our socket buffers below what was asked.
fn check_socket_caps(wanted: usize) {
    for (key, sysctl) in [("rmem_max", "net.core.rmem_max"), ("wmem_max", "net.core.wmem_max")] {
        if let Some(cap) = read_sysctl(key) {
            if cap < wanted {
                tracing::warn!(
                    "kernel caps socket buffers at {cap} bytes ({sysctl}), below the {wanted} requested: \
                     large PointCloud2 bursts may be dropped. Raise it with `sysctl -w {sysctl}={wanted}`"
                );
            }
        }
    }
}

fn dds_err(e: impl std::fmt::Debug) -> CreateError {
    CreateError::Dds(format!("{e:?}"))
}

fn to_dds_qos(q: &Qos, depth: usize) -> QosPolicies {
    QosPolicyBuilder::new()
        .history(History::KeepLast { depth: depth.clamp(1, i32::MAX as usize) as i32 })
        .reliability(match q.reliability {
            QReliability::BestEffort => Reliability::BestEffort,
            QReliability::Reliable => Reliability::Reliable { max_blocking_time: rustdds::Duration::from_millis(100) },
        })
        .durability(match q.durability {
            QDurability::Volatile => Durability::Volatile,
            QDurability::TransientLocal => Durability::TransientLocal,
        })
        .build()
}

/// A reliable reader keeps every sample it acknowledged until the application takes it
/// (keep-all): with keep-last, a burst larger than `depth` that arrives while the
/// application is busy would be acknowledged and then overwritten, a silent loss. The
/// writer's send window (its depth) still bounds what is in flight.
///
/// RustDDS keeps received samples in a per-topic cache that evicts the oldest beyond its
/// resource limit (64 samples unless told) whether or not the reader took them, so a
/// subscriber descheduled for a burst of 64 messages lost them. The limit is raised to
/// `max(depth, READER_BACKLOG)` samples: main-topic samples are at most one chunk
/// (`chunk_bytes`, 60 kB by default), so the backlog is bounded by ~60 MB per topic.
fn reader_qos(q: &Qos, base: QosPolicies, depth: usize) -> QosPolicies {
    if q.is_reliable() && q.durability == QDurability::Volatile {
        let samples = depth.max(READER_BACKLOG).min(i32::MAX as usize) as i32;
        QosPolicies::builder()
            .history(History::KeepAll)
            .reliability(Reliability::Reliable { max_blocking_time: rustdds::Duration::from_millis(100) })
            .durability(Durability::Volatile)
            .resource_limits(ResourceLimits {
                max_samples: samples,
                max_instances: 1,
                max_samples_per_instance: samples,
            })
            .build()
    } else {
        base
    }
}

/// A transient-local writer keeps at most `depth` samples for late joiners.
///
/// RustDDS trims a durable writer's history only in its cache cleaning (every 6 s), and
/// only below what every matched reader acknowledged: with no reader yet it kept every
/// sample up to 8,192 (a latched 16 MB map's chunk topic: ~0.5 GB) and handed them all to
/// the first late joiner. With `max_samples = depth` the cleaning keeps the last `depth`,
/// so a late joiner gets the last `depth` samples once the writer has been quiet for one
/// cleaning period (before it, possibly a few older ones too, still in order). The same
/// limit is RustDDS's reliable send window, so at most `depth` samples are unacknowledged
/// (what a late joiner must be able to repair anyway). Volatile writers are unchanged: they
/// trim to `depth` on every write while no reader is matched.
fn writer_qos(q: &Qos, base: QosPolicies, depth: usize) -> QosPolicies {
    if q.durability == QDurability::TransientLocal {
        let samples = depth.clamp(1, i32::MAX as usize) as i32;
        base.modify_by(
            &QosPolicies::builder()
                .resource_limits(ResourceLimits {
                    max_samples: samples,
                    max_instances: 1,
                    max_samples_per_instance: samples,
                })
                .build(),
        )
    } else {
        base
    }
}

/// Samples a reliable subscriber holds before the oldest untaken one is evicted.
const READER_BACKLOG: usize = 1024;

/// History depth of the chunk topic: enough chunks for `depth` messages of 16 MB.
fn chunk_depth(q: &Qos, chunk_bytes: usize) -> usize {
    let per_msg = (16usize << 20).div_ceil(chunk_bytes.max(1));
    (per_msg * q.depth.max(2)).min(1 << 16)
}

impl DdsContext {
    pub fn new(config: DdsConfig) -> Result<Self, CreateError> {
        check_socket_caps(config.socket_buffer_bytes);
        let mut builder = DomainParticipantBuilder::new(config.domain_id)
            .socket_receive_buffer_size(config.socket_buffer_bytes)
            .socket_send_buffer_size(config.socket_buffer_bytes);
        if config.localhost_only {
            builder = builder.with_only_networks([std::net::Ipv4Addr::LOCALHOST]);
        }
        let dp = builder.build().map_err(dds_err)?;
        let ros = ros2_client::Context::from_domain_participant(dp.clone()).map_err(dds_err)?;
        let qos = QosPolicyBuilder::new().build();
        let publisher = dp.create_publisher(&qos).map_err(dds_err)?;
        let subscriber = dp.create_subscriber(&qos).map_err(dds_err)?;
        Ok(Self { ros, dp, publisher, subscriber, config, next_writer_id: Arc::new(Mutex::new(0)) })
    }

    pub fn config(&self) -> &DdsConfig {
        &self.config
    }

    pub fn participant(&self) -> &DomainParticipant {
        &self.dp
    }

    /// ROS topics seen on the domain so far: (`/name`, `pkg/msg/Type`), sorted. DDS
    /// topics that are not ROS topics (no `rt/` prefix) are left out.
    pub fn discovered_topics(&self) -> Vec<(String, String)> {
        let mut out: Vec<(String, String)> = self
            .dp
            .discovered_topics()
            .iter()
            .filter_map(|t| {
                let name = t.topic_name().strip_prefix("rt")?.to_string();
                let ty = t.type_name();
                let ros_ty = match ty.split_once("::dds_::") {
                    Some((pkg, n)) => format!("{}/{}", pkg.replace("::", "/"), n.trim_end_matches('_')),
                    None => ty.clone(),
                };
                Some((name, ros_ty))
            })
            .collect();
        out.sort();
        out.dedup();
        out
    }

    /// A ros2-client node, which announces the node on the ROS graph and names topics.
    pub fn ros_node(&self, namespace: &str, name: &str) -> Result<ros2_client::Node, CreateError> {
        let nn = NodeName::new(namespace, name).map_err(|e| CreateError::TopicName {
            topic: format!("{namespace}/{name}"),
            why: format!("node name: {e:?}"),
        })?;
        self.ros.new_node(nn, NodeOptions::new().enable_rosout(false)).map_err(dds_err)
    }

    fn topic(
        &self,
        node: &ros2_client::Node,
        topic: &str,
        package: &str,
        type_name: &str,
        qos: &QosPolicies,
    ) -> Result<rustdds::Topic, CreateError> {
        let name =
            Name::parse(topic).map_err(|e| CreateError::TopicName { topic: topic.into(), why: format!("{e:?}") })?;
        node.create_topic(&name, MessageTypeName::new(package, type_name), &ros2_client::QosProfile::from(qos))
            .map_err(dds_err)
    }

    pub fn publisher<T: RosMessage>(
        &self,
        node: &ros2_client::Node,
        topic: &str,
        qos: &Qos,
    ) -> Result<DdsPublisher, CreateError> {
        let d = T::DESCRIPTOR;
        let dq = to_dds_qos(qos, qos.depth);
        let t = self.topic(node, topic, d.package, d.name, &dq)?;
        let wq = writer_qos(qos, dq, qos.depth);
        let writer = self.publisher.create_datawriter_no_key::<Encoded, PassThrough>(&t, Some(wq)).map_err(dds_err)?;
        let chunk_writer = if self.config.chunk_bytes > 0 {
            let depth = chunk_depth(qos, self.config.chunk_bytes);
            let cq = to_dds_qos(qos, depth);
            let ct = self.topic(node, &format!("{topic}/_chunks"), "tjy_msgs", "MessageChunk", &cq)?;
            let cq = writer_qos(qos, cq, depth);
            Some(self.publisher.create_datawriter_no_key::<Encoded, PassThrough>(&ct, Some(cq)).map_err(dds_err)?)
        } else {
            None
        };
        let writer_id = {
            let mut n = self.next_writer_id.lock().unwrap_or_else(|e| e.into_inner());
            *n += 1;
            *n
        };
        Ok(DdsPublisher {
            writer,
            chunk_writer,
            chunk_bytes: self.config.chunk_bytes,
            topic: topic.into(),
            // Unique per process and writer; subscribers also key by writer GUID.
            message_base: (u64::from(std::process::id()) << 40) ^ (writer_id << 32),
            seq: Mutex::new(0),
            matched: Mutex::new((0, 0)),
        })
    }

    pub fn subscriber<T: RosMessage>(
        &self,
        node: &ros2_client::Node,
        topic: &str,
        qos: &Qos,
    ) -> Result<DdsSubscriber<T>, CreateError> {
        let d = T::DESCRIPTOR;
        let dq = to_dds_qos(qos, qos.depth);
        let t = self.topic(node, topic, d.package, d.name, &dq)?;
        let dq = reader_qos(qos, dq, qos.depth);
        let mut reader =
            self.subscriber.create_datareader_no_key::<Decoded<T>, TjyAdapter<T>>(&t, Some(dq)).map_err(dds_err)?;
        let poll = Poll::new().map_err(dds_err)?;
        poll.registry().register(&mut reader, Token(0), Interest::READABLE).map_err(dds_err)?;
        let chunk_reader = if self.config.chunk_bytes > 0 {
            let cq = to_dds_qos(qos, chunk_depth(qos, self.config.chunk_bytes));
            let ct = self.topic(node, &format!("{topic}/_chunks"), "tjy_msgs", "MessageChunk", &cq)?;
            let cq = reader_qos(qos, cq, chunk_depth(qos, self.config.chunk_bytes));
            let mut r = self
                .subscriber
                .create_datareader_no_key::<Decoded<MessageChunk>, TjyAdapter<MessageChunk>>(&ct, Some(cq))
                .map_err(dds_err)?;
            poll.registry().register(&mut r, Token(1), Interest::READABLE).map_err(dds_err)?;
            Some(r)
        } else {
            None
        };
        Ok(DdsSubscriber {
            reader,
            chunk_reader,
            poll,
            events: Events::with_capacity(8),
            partials: BTreeMap::new(),
            max_message_bytes: self.config.max_message_bytes,
            topic: topic.into(),
            _t: PhantomData,
        })
    }
}

/// DDS time (seconds and 1/2^32 fractions) to Unix nanoseconds.
fn timestamp_ns(t: rustdds::Timestamp) -> i64 {
    let ticks = t.to_ticks();
    let secs = (ticks >> 32) as i64;
    let frac = (ticks & 0xffff_ffff) as i64;
    secs * 1_000_000_000 + ((frac * 1_000_000_000) >> 32)
}

fn ns_timestamp(ns: i64) -> rustdds::Timestamp {
    let secs = (ns / 1_000_000_000) as u64;
    let frac = (((ns % 1_000_000_000) as u64) << 32) / 1_000_000_000;
    rustdds::Timestamp::from_ticks((secs << 32) | frac)
}

// ---- Serialisation adapters ----------------------------------------------------------------

/// A sample already encoded as a CDR body (RustDDS adds the encapsulation header).
pub struct Encoded(pub Bytes);

impl std::fmt::Debug for Encoded {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Encoded({} bytes)", self.0.len())
    }
}

pub struct PassThrough;

impl SerializerAdapter<Encoded> for PassThrough {
    type Error = std::convert::Infallible;
    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }
    fn to_bytes(value: &Encoded) -> Result<Bytes, Self::Error> {
        Ok(value.0.clone()) // reference count, not a copy
    }
}

/// What the reader hands us: the decoded message or why it could not be decoded.
pub struct Decoded<T>(pub Result<T, CdrError>);

pub struct TjyAdapter<T>(PhantomData<T>);

const ENCODINGS: [RepresentationIdentifier; 2] = [RepresentationIdentifier::CDR_LE, RepresentationIdentifier::CDR_BE];

impl<T: RosMessage> DeserializerAdapter<Decoded<T>> for TjyAdapter<T> {
    type Error = CdrError;
    type Decoded = Decoded<T>;
    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        &ENCODINGS
    }
    fn transform_decoded(decoded: Decoded<T>) -> Decoded<T> {
        decoded
    }
}

pub struct TjyDecoder<T>(PhantomData<T>);

impl<T> Clone for TjyDecoder<T> {
    fn clone(&self) -> Self {
        Self(PhantomData)
    }
}

impl<T: RosMessage> DefaultDecoder<Decoded<T>> for TjyAdapter<T> {
    type Decoder = TjyDecoder<T>;
    const DECODER: Self::Decoder = TjyDecoder(PhantomData);
}

impl<'de, T: RosMessage> Decode<'de, Decoded<T>> for TjyDecoder<T> {
    type Error = CdrError;
    fn decode_bytes(self, input: &'de [u8], encoding: RepresentationIdentifier) -> Result<Decoded<T>, CdrError> {
        note_copy(input.len()); // deserialisation out of the DDS receive buffer
                                // Never fail here: a failure would be swallowed by the DDS stack; we want to count it.
        Ok(Decoded(if encoding == RepresentationIdentifier::CDR_BE {
            Err(CdrError::new(CdrErrorKind::BigEndianUnsupported, 0).in_field(T::DESCRIPTOR.name))
        } else {
            T::from_cdr_body(input)
        }))
    }
}

// ---- Publisher ------------------------------------------------------------------------------

pub struct DdsPublisher {
    writer: DataWriter<Encoded, PassThrough>,
    chunk_writer: Option<DataWriter<Encoded, PassThrough>>,
    chunk_bytes: usize,
    topic: String,
    message_base: u64,
    seq: Mutex<u64>,
    /// Currently matched readers of (topic, chunk topic), from status events.
    matched: Mutex<(i32, i32)>,
}

impl DdsPublisher {
    fn werr(&self, e: impl std::fmt::Debug) -> PublishError {
        PublishError::Dds { topic: self.topic.clone(), why: format!("{e:?}") }
    }

    pub fn publish<T: RosMessage>(&self, msg: &T) -> Result<(), PublishError> {
        let sent = ns_timestamp(wall_ns());
        let body = msg.to_cdr_body();
        note_copy(body.len()); // serialisation
        self.publish_body(body, sent)
    }

    /// Pre-encoded CDR: the body after the 4-byte encapsulation header is sent as it is
    /// (a buffer shorter than the header goes as an empty body: still malformed).
    pub fn publish_cdr(&self, cdr: &[u8]) -> Result<(), PublishError> {
        let body = cdr.get(4..).unwrap_or_default().to_vec();
        note_copy(body.len());
        self.publish_body(body, ns_timestamp(wall_ns()))
    }

    /// A cloud whose points are written straight into the encode buffer (no
    /// serialisation copy of the points).
    pub fn publish_cloud_with(
        &self,
        meta: &tjy_msgs::PointCloud2,
        len: usize,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<(), PublishError> {
        let mut w = CdrWriter::body_only(len + 256 + meta.fields.len() * 32);
        tjy_msgs::PointCloud2::encode_filled(meta, len, &mut w, fill);
        // Stamped once the producer is done: what follows is the transport's work.
        self.publish_body(w.into_inner(), ns_timestamp(wall_ns()))
    }

    /// Wait until every matched reliable reader has acknowledged everything written (on
    /// the topic and its chunk topic), up to `max`; whether they all did.
    pub fn wait_for_acks(&self, max: Duration) -> bool {
        let t0 = std::time::Instant::now();
        let main = self.writer.wait_for_acknowledgments(max).unwrap_or(false);
        let left = max.saturating_sub(t0.elapsed());
        let chunks = self.chunk_writer.as_ref().is_none_or(|w| w.wait_for_acknowledgments(left).unwrap_or(false));
        main && chunks
    }

    fn publish_body(&self, body: Vec<u8>, sent: rustdds::Timestamp) -> Result<(), PublishError> {
        match &self.chunk_writer {
            Some(cw) if body.len() > self.chunk_bytes => self.publish_chunked(cw, &body, sent),
            _ => self.write(&self.writer, Encoded(Bytes::from(body)), sent),
        }
    }

    /// Write one sample; while a reliable writer's send window is full (readers have not
    /// acknowledged enough yet), keep waiting instead of dropping: back-pressure, bounded
    /// by `WRITE_BLOCK_LIMIT` so a dead reader cannot stall a node forever.
    fn write(
        &self,
        w: &DataWriter<Encoded, PassThrough>,
        data: Encoded,
        sent: rustdds::Timestamp,
    ) -> Result<(), PublishError> {
        let started = Instant::now();
        let mut data = data;
        loop {
            match w.write(data, Some(sent)) {
                Ok(()) => return Ok(()),
                Err(rustdds::dds::result::WriteError::WouldBlock { data: back })
                    if started.elapsed() < WRITE_BLOCK_LIMIT =>
                {
                    data = back;
                }
                Err(e) => return Err(self.werr(e)),
            }
        }
    }

    fn publish_chunked(
        &self,
        cw: &DataWriter<Encoded, PassThrough>,
        body: &[u8],
        sent: rustdds::Timestamp,
    ) -> Result<(), PublishError> {
        let seq = {
            let mut s = self.seq.lock().unwrap_or_else(|e| e.into_inner());
            *s += 1;
            *s
        };
        let message_id = self.message_base | (seq & 0xffff_ffff);
        let count = body.len().div_ceil(self.chunk_bytes);
        note_copy(body.len()); // into the chunks
        for (index, piece) in body.chunks(self.chunk_bytes).enumerate() {
            // The MessageChunk CDR layout, written directly around the slice (one copy).
            let mut w = CdrWriter::body_only(piece.len() + 32);
            tjy_msgs::Cdr::encode(&message_id, &mut w);
            tjy_msgs::Cdr::encode(&(index as u32), &mut w);
            tjy_msgs::Cdr::encode(&(count as u32), &mut w);
            tjy_msgs::Cdr::encode(&(body.len() as u64), &mut w);
            w.write_byte_seq(piece);
            self.write(cw, Encoded(Bytes::from(w.into_inner())), sent)?;
        }
        Ok(())
    }

    /// Fold the writers' pending status events into the matched-reader counts.
    fn update_matches(&self) -> (usize, usize) {
        let mut m = self.matched.lock().unwrap_or_else(|e| e.into_inner());
        let drain = |w: &DataWriter<Encoded, PassThrough>, count: &mut i32| {
            while let Some(status) = w.try_recv_status() {
                match status {
                    DataWriterStatus::PublicationMatched { current, .. } => *count = current.count(),
                    other => tracing::debug!(topic = %self.topic, ?other, "DDS writer status"),
                }
            }
        };
        drain(&self.writer, &mut m.0);
        if let Some(cw) = &self.chunk_writer {
            drain(cw, &mut m.1);
        }
        (m.0.max(0) as usize, m.1.max(0) as usize)
    }

    /// DDS readers matched on the topic itself (any DDS implementation).
    pub fn subscriber_count(&self) -> usize {
        self.update_matches().0
    }

    /// Readers matched on both the topic and its chunk topic (tjy subscribers).
    pub fn full_subscriber_count(&self) -> usize {
        let (plain, chunk) = self.update_matches();
        if self.chunk_writer.is_some() {
            plain.min(chunk)
        } else {
            plain
        }
    }
}

// ---- Subscriber -----------------------------------------------------------------------------

struct Partial {
    count: u32,
    total: usize,
    received: u32,
    have: Vec<bool>,
    buf: Vec<u8>,
    started: Instant,
}

/// How long a reliable write waits for a full send window before it fails.
const WRITE_BLOCK_LIMIT: Duration = Duration::from_secs(10);

/// At most this many messages may be half-received per subscriber; older ones are
/// reported as lost.
const MAX_PARTIALS: usize = 4;

pub struct DdsSubscriber<T: RosMessage> {
    reader: DataReader<Decoded<T>, TjyAdapter<T>>,
    chunk_reader: Option<DataReader<Decoded<MessageChunk>, TjyAdapter<MessageChunk>>>,
    poll: Poll,
    events: Events,
    partials: BTreeMap<(GUID, u64), Partial>,
    max_message_bytes: usize,
    topic: String,
    _t: PhantomData<T>,
}

impl<T: RosMessage> DdsSubscriber<T> {
    fn rerr(&self, e: impl std::fmt::Debug) -> RecvError {
        RecvError::Dds { topic: self.topic.clone(), why: format!("{e:?}") }
    }

    fn malformed(&self, why: String) -> Event<T> {
        Event::Malformed(Malformed { topic: self.topic.clone(), type_name: T::DESCRIPTOR.ros_name(), why })
    }

    fn finish(&self, decoded: Result<T, CdrError>, seq: u64, sent_ns: i64) -> Event<T> {
        match decoded {
            Ok(m) => match check_message(&self.topic, &m) {
                Ok(()) => Event::Message(Sample {
                    body: Body::Owned(m),
                    info: SampleInfo { seq, sent_ns, received_ns: wall_ns() },
                }),
                Err(e) => Event::Malformed(e),
            },
            Err(e) => self.malformed(e.to_string()),
        }
    }

    /// Add one chunk; returns an event when it completes a message or is bad.
    fn on_chunk(&mut self, writer: GUID, sent_ns: i64, chunk: Result<MessageChunk, CdrError>) -> Option<Event<T>> {
        let c = match chunk {
            Ok(c) => c,
            Err(e) => return Some(self.malformed(format!("chunk: {e}"))),
        };
        let total = c.total_bytes as usize;
        let len = c.data.len();
        if c.count == 0 || c.index >= c.count || total > self.max_message_bytes || len > total {
            return Some(self.malformed(format!(
                "chunk {}/{} of message {:#x} with {len} bytes of {total} is inconsistent",
                c.index, c.count, c.message_id
            )));
        }
        // All chunks but the last have the same length; the last one ends the message.
        let offset = if c.index + 1 == c.count { total - len } else { c.index as usize * len };
        if offset + len > total {
            return Some(self.malformed(format!("chunk {} of message {:#x} runs past its end", c.index, c.message_id)));
        }
        let key = (writer, c.message_id);
        let mut evicted = None;
        if !self.partials.contains_key(&key) && self.partials.len() >= MAX_PARTIALS {
            if let Some(oldest) = self.partials.iter().min_by_key(|(_, p)| p.started).map(|(k, _)| *k) {
                if let Some(p) = self.partials.remove(&oldest) {
                    evicted =
                        Some(format!("message {:#x} lost: {} of {} chunks arrived", oldest.1, p.received, p.count));
                }
            }
        }
        let p = self.partials.entry(key).or_insert_with(|| Partial {
            count: c.count,
            total,
            received: 0,
            have: vec![false; c.count as usize],
            buf: vec![0; total],
            started: Instant::now(),
        });
        if p.count != c.count || p.total != total {
            return Some(self.malformed(format!("chunks of message {:#x} disagree on its size", c.message_id)));
        }
        if !p.have[c.index as usize] {
            p.have[c.index as usize] = true;
            p.received += 1;
            p.buf[offset..offset + len].copy_from_slice(&c.data);
        }
        if p.received == p.count {
            if let Some(p) = self.partials.remove(&key) {
                note_copy(p.total); // reassembly
                note_copy(p.total); // deserialisation (a new buffer, or the in-place move below)
                let decoded = if std::any::TypeId::of::<T>() == std::any::TypeId::of::<tjy_msgs::PointCloud2>() {
                    // The reassembly buffer becomes the cloud's `data`.
                    match tjy_msgs::PointCloud2::from_cdr_body_vec(p.buf) {
                        Ok(c) => super::cast_box::<tjy_msgs::PointCloud2, T>(c)
                            .map_err(|_| CdrError::new(CdrErrorKind::Invalid("internal: type mix-up".into()), 0)),
                        Err(e) => Err(e),
                    }
                } else {
                    T::from_cdr_body(&p.buf)
                };
                return Some(self.finish(decoded, c.message_id & 0xffff_ffff, sent_ns));
            }
        }
        evicted.map(|why| self.malformed(why))
    }

    fn try_take(&mut self) -> Result<Option<Event<T>>, RecvError> {
        if let Some(s) = self.reader.take_next_sample().map_err(|e| self.rerr(e))? {
            let sent_ns = s.sample_info().source_timestamp().map_or(0, timestamp_ns);
            return Ok(Some(self.finish(s.into_value().0, 0, sent_ns)));
        }
        loop {
            let Some(r) = self.chunk_reader.as_mut() else {
                return Ok(None);
            };
            let Some(s) = r
                .take_next_sample()
                .map_err(|e| RecvError::Dds { topic: self.topic.clone(), why: format!("{e:?}") })?
            else {
                return Ok(None);
            };
            let writer = s.sample_info().writer_guid();
            let sent_ns = s.sample_info().source_timestamp().map_or(0, timestamp_ns);
            if let Some(ev) = self.on_chunk(writer, sent_ns, s.into_value().0) {
                return Ok(Some(ev));
            }
        }
    }

    pub fn next_event(&mut self, timeout: Duration) -> Result<Option<Event<T>>, RecvError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(ev) = self.try_take()? {
                return Ok(Some(ev));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            match self.poll.poll(&mut self.events, Some(left)) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.rerr(e)),
            }
        }
    }
}
