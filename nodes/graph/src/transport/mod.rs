//! One publish/subscribe API over three backends:
//! - `dds`: ROS 2 wire compatible (ros2-client / RustDDS);
//! - `iceoryx2`: zero-copy shared memory between processes on one host;
//! - `inproc`: nodes in one process share `Arc`s.
//!
//! Every subscriber validates what it receives; a malformed message (bad CDR, an
//! inconsistent PointCloud2) is counted, logged once per occurrence, surfaced through
//! [`Subscriber::next_event`] and skipped by [`Subscriber::recv_timeout`], and the
//! subscriber keeps receiving.

pub mod dds;
pub mod inproc;
pub mod shm;
mod wake;

use std::any::Any;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tjy_msgs::{PointCloud2, PointCloud2View, RosMessage};

pub use dds::DdsConfig;

/// Which transport carries a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    Dds,
    Iceoryx2,
    Inproc,
}

impl std::str::FromStr for Backend {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "dds" => Ok(Self::Dds),
            "iceoryx2" | "shm" => Ok(Self::Iceoryx2),
            "inproc" => Ok(Self::Inproc),
            other => Err(format!("unknown transport '{other}' (expected dds, iceoryx2 or inproc)")),
        }
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Dds => "dds",
            Self::Iceoryx2 => "iceoryx2",
            Self::Inproc => "inproc",
        })
    }
}

/// Errors creating a publisher or subscriber.
#[derive(Debug, thiserror::Error)]
pub enum CreateError {
    #[error("invalid topic name '{topic}': {why}")]
    TopicName { topic: String, why: String },
    #[error("DDS: {0}")]
    Dds(String),
    #[error("iceoryx2 topic {topic}: {why}")]
    Iceoryx2 { topic: String, why: String },
    #[error("topic {topic} carries {existing}, not {requested}")]
    TypeMismatch { topic: String, existing: String, requested: String },
}

/// Errors publishing.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    #[error("DDS write on {topic}: {why}")]
    Dds { topic: String, why: String },
    #[error("iceoryx2 publish on {topic}: {why}")]
    Iceoryx2 { topic: String, why: String },
    #[error("message on {topic} is {size} bytes, the limit is {limit}")]
    TooLarge { topic: String, size: usize, limit: usize },
    #[error("undecodable message for {topic} (in-process hand-off needs a decodable message): {why}")]
    Undecodable { topic: String, why: String },
}

/// Errors receiving (the transport itself failed; malformed messages are not errors).
#[derive(Debug, thiserror::Error)]
pub enum RecvError {
    #[error("DDS read on {topic}: {why}")]
    Dds { topic: String, why: String },
    #[error("iceoryx2 receive on {topic}: {why}")]
    Iceoryx2 { topic: String, why: String },
}

/// A message that arrived but could not be used.
#[derive(Debug, Clone, thiserror::Error)]
#[error("malformed {type_name} on {topic}: {why}")]
pub struct Malformed {
    pub topic: String,
    pub type_name: String,
    pub why: String,
}

/// What a subscriber hands out: a message, or a report of a malformed one.
#[derive(Debug)]
pub enum Event<T: RosMessage> {
    Message(Sample<T>),
    Malformed(Malformed),
}

// ---- Payload copy accounting -------------------------------------------------------------
//
// How `payload_copies` stays honest: message bytes only move between buffers inside this
// module tree, and every such move (a CDR encode or decode, copying an owned cloud into a
// shared-memory loan, chunking and reassembly, cloning an `Arc`'d message to own it) calls
// `note_copy` right where the bytes are copied. Zero-copy paths (in-process `Arc`
// hand-off, iceoryx2 loans filled in place and read in place) have no such call, so a
// test or benchmark that sees 0 has really moved no payload byte. The counters are per
// process; the two-process benchmark adds the publisher's and the subscriber's.

static PAYLOAD_COPIES: AtomicU64 = AtomicU64::new(0);
static PAYLOAD_COPY_BYTES: AtomicU64 = AtomicU64::new(0);

#[inline]
pub(crate) fn note_copy(bytes: usize) {
    PAYLOAD_COPIES.fetch_add(1, Ordering::Relaxed);
    PAYLOAD_COPY_BYTES.fetch_add(bytes as u64, Ordering::Relaxed);
}

/// (copy operations, bytes copied) of message payloads in this process so far. Divide
/// the bytes by a message's size to get whole-payload copies per message.
pub fn payload_copies() -> (u64, u64) {
    (PAYLOAD_COPIES.load(Ordering::Relaxed), PAYLOAD_COPY_BYTES.load(Ordering::Relaxed))
}

/// Reassure the type system that a value of type `A` is a `B` (same `TypeId`), without
/// copying. Used where the PointCloud2 fast paths meet generic code.
pub(crate) fn cast_box<A: Any, B: Any>(a: A) -> Result<B, A> {
    let boxed: Box<dyn Any> = Box::new(a);
    match boxed.downcast::<B>() {
        Ok(b) => Ok(*b),
        Err(back) => match back.downcast::<A>() {
            Ok(a) => Err(*a),
            // The box was made from an `A` just above, so it downcasts back to `A`.
            Err(_) => unreachable!("box made from A downcasts to A"),
        },
    }
}

// ---- Samples -------------------------------------------------------------------------------

/// Metadata of a received sample.
#[derive(Debug, Clone, Copy, Default)]
pub struct SampleInfo {
    /// Publisher's sequence number, when the transport carries one.
    pub seq: u64,
    /// Wall-clock nanoseconds when the publisher handed the sample to the transport
    /// (iceoryx2: just before send; DDS: before encoding, as the source timestamp;
    /// in-process: at publish). 0 when the peer did not say (a non-tjy DDS writer
    /// without source timestamp).
    pub sent_ns: i64,
    /// Wall-clock nanoseconds when this process got the sample.
    pub received_ns: i64,
}

pub(crate) enum Body<T> {
    Owned(T),
    Shared(Arc<T>),
    ShmCloud(Box<shm::ShmCloudSample>),
}

/// A received message. Depending on the transport it is owned, shared with other
/// in-process subscribers, or (PointCloud2 over iceoryx2) still in the publisher's
/// shared memory.
pub struct Sample<T: RosMessage> {
    pub(crate) body: Body<T>,
    pub info: SampleInfo,
}

impl<T: RosMessage> std::fmt::Debug for Sample<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let how = match &self.body {
            Body::Owned(_) => "owned",
            Body::Shared(_) => "shared",
            Body::ShmCloud(_) => "shared-memory",
        };
        write!(f, "Sample<{}>({how}, {:?})", T::DESCRIPTOR.name, self.info)
    }
}

impl<T: RosMessage> Sample<T> {
    /// The message, when it is in this process's memory as a `T` (not for clouds still
    /// in shared memory: use [`Sample::view`] for those).
    pub fn get(&self) -> Option<&T> {
        match &self.body {
            Body::Owned(t) => Some(t),
            Body::Shared(t) => Some(t),
            Body::ShmCloud(_) => None,
        }
    }

    /// Take ownership; copies when the message is shared or in shared memory.
    pub fn into_owned(self) -> T {
        match self.body {
            Body::Owned(t) => t,
            Body::Shared(a) => Arc::try_unwrap(a).unwrap_or_else(|a| {
                note_copy(a.encoded_size_hint());
                (*a).clone()
            }),
            Body::ShmCloud(s) => {
                let cloud = s.to_owned_cloud();
                match cast_box::<PointCloud2, T>(cloud) {
                    Ok(t) => t,
                    // ShmCloud bodies are only built for T = PointCloud2.
                    Err(_) => unreachable!("shared-memory clouds are PointCloud2"),
                }
            }
        }
    }

    /// Whether the payload is read where the publisher wrote it (no copy).
    pub fn is_zero_copy(&self) -> bool {
        matches!(self.body, Body::ShmCloud(_) | Body::Shared(_))
    }
}

impl Sample<PointCloud2> {
    /// The cloud's points in place, whatever the transport.
    pub fn view(&self) -> PointCloud2View<'_> {
        match &self.body {
            Body::Owned(c) => PointCloud2View::trusted(c, &c.data),
            Body::Shared(c) => PointCloud2View::trusted(c, &c.data),
            Body::ShmCloud(s) => s.view(),
        }
    }
}

// ---- Publisher / Subscriber -----------------------------------------------------------------

pub(crate) enum PubInner<T: RosMessage> {
    Inproc(inproc::InprocPublisher<T>),
    Shm(shm::ShmPublisher),
    Dds(dds::DdsPublisher),
}

/// Publishes `T` on one topic.
pub struct Publisher<T: RosMessage> {
    pub(crate) inner: PubInner<T>,
    pub(crate) topic: String,
    pub(crate) ready: Arc<crate::ready::Readiness>,
}

impl<T: RosMessage> std::fmt::Debug for Publisher<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Publisher<{}>({})", T::DESCRIPTOR.name, self.topic)
    }
}

impl<T: RosMessage> Publisher<T> {
    pub fn topic(&self) -> &str {
        &self.topic
    }

    pub fn backend(&self) -> Backend {
        match self.inner {
            PubInner::Inproc(_) => Backend::Inproc,
            PubInner::Shm(_) => Backend::Iceoryx2,
            PubInner::Dds(_) => Backend::Dds,
        }
    }

    /// Publish a message (moved in: in-process subscribers share it without a copy).
    pub fn publish(&self, msg: T) -> Result<(), PublishError> {
        self.ready.publishing();
        match &self.inner {
            PubInner::Inproc(p) => p.publish(Arc::new(msg)),
            PubInner::Shm(p) => p.publish(&msg),
            PubInner::Dds(p) => p.publish(&msg),
        }
    }

    /// Publish a message that is already shared.
    pub fn publish_shared(&self, msg: Arc<T>) -> Result<(), PublishError> {
        self.ready.publishing();
        match &self.inner {
            PubInner::Inproc(p) => p.publish(msg),
            PubInner::Shm(p) => p.publish(&*msg),
            PubInner::Dds(p) => p.publish(&*msg),
        }
    }

    /// Publish a message that is already CDR-encoded (with its 4-byte encapsulation
    /// header), as a bag player does: the bytes are sent as they are, unchecked, so a
    /// corrupt recording reaches the subscribers, which count and skip what they cannot
    /// decode. In-process hand-off carries typed messages only: there the bytes are
    /// decoded first and an undecodable message is an error naming the topic.
    pub fn publish_cdr(&self, cdr: &[u8]) -> Result<(), PublishError> {
        self.ready.publishing();
        match &self.inner {
            PubInner::Inproc(p) => {
                let m = T::from_cdr(cdr)
                    .map_err(|e| PublishError::Undecodable { topic: self.topic().to_string(), why: e.to_string() })?;
                p.publish(Arc::new(m))
            }
            PubInner::Shm(p) => p.publish_cdr(cdr),
            PubInner::Dds(p) => p.publish_cdr(cdr),
        }
    }

    /// Wait until at least `n` subscribers are matched (for DDS: on the topic and its
    /// chunk topic, so that large messages reach them too). Returns whether they were.
    pub fn wait_for_subscribers(&self, n: usize, timeout: Duration) -> bool {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if self.full_subscriber_count() >= n {
                return true;
            }
            if std::time::Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Wait until every matched subscriber has everything published so far, up to
    /// `timeout` (before a publisher that is done goes away): DDS waits for the reliable
    /// readers' acknowledgements; iceoryx2 and inproc deliver into the subscribers'
    /// queues at publish time. Whether they all had it in time.
    pub fn wait_for_acks(&self, timeout: Duration) -> bool {
        match &self.inner {
            PubInner::Dds(p) => p.wait_for_acks(timeout),
            _ => true,
        }
    }

    /// Subscribers matched so that every message reaches them: for DDS, on the topic and
    /// its chunk topic (tjy subscribers; a plain ROS 2 reader matches the topic only).
    pub fn full_subscriber_count(&self) -> usize {
        match &self.inner {
            PubInner::Dds(p) => p.full_subscriber_count(),
            _ => self.subscriber_count(),
        }
    }

    /// iceoryx2 only: sends whose subscribers were woken through their eventfds, and
    /// through iceoryx2's event service (`shm`'s wake-ups); `None` on other backends.
    pub fn shm_wake_counts(&self) -> Option<(u64, u64)> {
        match &self.inner {
            PubInner::Shm(p) => Some(p.wake_counts()),
            _ => None,
        }
    }

    /// Subscribers currently matched.
    pub fn subscriber_count(&self) -> usize {
        match &self.inner {
            PubInner::Inproc(p) => p.subscriber_count(),
            PubInner::Shm(p) => p.subscriber_count(),
            PubInner::Dds(p) => p.subscriber_count(),
        }
    }
}

impl Publisher<PointCloud2> {
    /// Publish a cloud whose point bytes are written in place by `fill` (given a zeroed
    /// buffer of `meta.row_step * meta.height` bytes). Over iceoryx2 the buffer is the
    /// shared-memory sample itself: no copy, no serialisation. `meta.data` is ignored.
    /// `fill` may run more than once (a reliable iceoryx2 send that must be repeated).
    pub fn publish_cloud_with(&self, meta: &PointCloud2, mut fill: impl FnMut(&mut [u8])) -> Result<(), PublishError> {
        let len = meta.row_step as usize * meta.height as usize;
        self.ready.publishing();
        match &self.inner {
            PubInner::Shm(p) => p.publish_cloud_with(meta, len, fill),
            PubInner::Dds(p) => p.publish_cloud_with(meta, len, fill),
            PubInner::Inproc(_) => {
                let mut cloud = PointCloud2 { data: vec![0; len], ..meta.clone() };
                fill(&mut cloud.data);
                self.publish(cloud)
            }
        }
    }
}

pub(crate) enum SubInner<T: RosMessage> {
    Inproc(inproc::InprocSubscriber<T>),
    Shm(shm::ShmSubscriber<T>),
    Dds(dds::DdsSubscriber<T>),
}

/// Counters of one subscriber.
#[derive(Debug, Clone, Copy, Default)]
pub struct SubscriberStats {
    pub received: u64,
    pub malformed: u64,
}

/// Receives `T` from one topic.
pub struct Subscriber<T: RosMessage> {
    pub(crate) inner: SubInner<T>,
    pub(crate) topic: String,
    pub(crate) stats: SubscriberStats,
    pub(crate) ready: Arc<crate::ready::Readiness>,
}

impl<T: RosMessage> std::fmt::Debug for Subscriber<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Subscriber<{}>({})", T::DESCRIPTOR.name, self.topic)
    }
}

impl<T: RosMessage> Subscriber<T> {
    pub fn topic(&self) -> &str {
        &self.topic
    }

    pub fn stats(&self) -> SubscriberStats {
        self.stats
    }

    /// Wait up to `timeout` for the next message or malformed-message report. Blocks on
    /// the transport's wake-up primitive (condvar, iceoryx2 WaitSet, mio poll), never
    /// spins.
    pub fn next_event(&mut self, timeout: Duration) -> Result<Option<Event<T>>, RecvError> {
        self.ready.receiving();
        let ev = match &mut self.inner {
            SubInner::Inproc(s) => s.next_event(timeout),
            SubInner::Shm(s) => s.next_event(timeout)?,
            SubInner::Dds(s) => s.next_event(timeout)?,
        };
        match &ev {
            Some(Event::Message(_)) => self.stats.received += 1,
            Some(Event::Malformed(m)) => {
                self.stats.malformed += 1;
                tracing::warn!(topic = %self.topic, malformed_total = self.stats.malformed, "{m}");
            }
            None => {}
        }
        Ok(ev)
    }

    /// Wait up to `timeout` for the next good message; malformed ones are counted, logged
    /// and skipped.
    pub fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Sample<T>>, RecvError> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            match self.next_event(left)? {
                Some(Event::Message(s)) => return Ok(Some(s)),
                Some(Event::Malformed(_)) => continue,
                None => return Ok(None),
            }
        }
    }
}

/// Decode-side validation shared by all backends: run the type's semantic checks.
pub(crate) fn check_message<T: RosMessage>(topic: &str, msg: &T) -> Result<(), Malformed> {
    msg.validate_message().map_err(|why| Malformed {
        topic: topic.to_string(),
        type_name: T::DESCRIPTOR.ros_name(),
        why,
    })
}
