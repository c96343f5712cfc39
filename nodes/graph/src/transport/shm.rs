//! iceoryx2 transport: zero-copy shared memory between processes on one host.
//!
//! Each topic is an iceoryx2 publish-subscribe service of `[u8]` slices with a
//! [`ShmHeader`] user header, plus an event service that wakes subscribers. A
//! PointCloud2's point bytes are the slice itself (filled in place by the publisher, read
//! in place by subscribers); other messages travel as CDR in the slice.
//!
//! Subscribers block on an iceoryx2 `WaitSet` attached to the topic's listener and to an
//! eventfd of their own, which they hand to the topic's publishers: a publisher that holds
//! one from every listener writes to those instead of sending iceoryx2's wake-up
//! datagrams (p50 ~12 µs sooner here, `BENCHMARKS.md`; [`super::wake`]). On start the context removes the
//! stale resources of nodes whose process died.

use super::wake::{inbox_path, remove_stale_inboxes, ring, Inbox, WakeFd};
use super::{
    check_message, note_copy, Body, CreateError, Event, Malformed, PublishError, RecvError, Sample, SampleInfo,
};
use crate::clock::wall_ns;
use crate::qos::{Durability, Qos};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample as IoxSample;
use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::collections::VecDeque;
use std::marker::PhantomData;
use std::os::fd::OwnedFd;
use std::os::unix::ffi::OsStrExt;
use std::path::PathBuf;
use std::rc::{Rc, Weak};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tjy_msgs::shm::{kind, ShmCloudMeta, ShmHeader};
use tjy_msgs::{PointCloud2, PointCloud2View, RosMessage};

type Svc = ipc::Service;

/// Service limits. They are fixed (not per QoS) because every participant of a service
/// must agree on them; the QoS depth maps onto the subscriber's buffer within them.
const MAX_PUBLISHERS: usize = 8;
const MAX_SUBSCRIBERS: usize = 8;
const MAX_BUFFER: usize = 8;
const HISTORY: usize = 8;
const MAX_BORROWED: usize = 2;
/// Slices start at this size and grow by powers of two as bigger messages come.
const INITIAL_SLICE: usize = 64 * 1024;
static NEXT_PUBLISHER: AtomicU64 = AtomicU64::new(1);

/// Tries a subscriber makes to hand its eventfd to a publisher whose inbox is full.
const OFFER_TRIES: u32 = 8;

/// How long a reliable publisher keeps retrying a subscriber whose buffer stays full.
/// A subscriber busy for a while (a segmenter labels a tile in 5-20 s on 2 cores) with a
/// burst queued behind its full buffer makes the publisher wait this long per sample.
const RELIABLE_RETRY_LIMIT: Duration = Duration::from_secs(120);

/// Per-process iceoryx2 state: one iceoryx2 node (they are cheap, but one per tjy
/// node keeps ownership simple).
pub struct ShmContext {
    node: Node<Svc>,
    config: Config,
    domain: String,
    /// iceoryx2's root folder, where publishers' wake-up inboxes live too.
    root: PathBuf,
    /// Publishers take subscribers' eventfds (the default); `TJY_SHM_WAKE=iceoryx2` makes
    /// them wake through iceoryx2's event service only.
    eventfd_wake: bool,
}

impl std::fmt::Debug for ShmContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ShmContext")
    }
}

fn iox_err(topic: &str, e: impl std::fmt::Debug) -> CreateError {
    CreateError::Iceoryx2 { topic: topic.into(), why: format!("{e:?}") }
}

/// The iceoryx2 configuration for a tjy "shm domain": all files it creates carry the
/// prefix `tjy_<domain>_`, so graphs (and tests) with different domains never meet.
fn config_for(domain: &str) -> Result<Config, CreateError> {
    let mut cfg = Config::default();
    let prefix = format!("tjy_{domain}_");
    cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| iox_err(domain, e))?;
    Ok(cfg)
}

impl ShmContext {
    pub fn new(node_name: &str, domain: &str) -> Result<Self, CreateError> {
        set_log_level_from_env_or(LogLevel::Error);
        let cfg = config_for(domain)?;
        let cleaned = cleanup_stale(&cfg);
        if cleaned > 0 {
            tracing::info!(domain, cleaned, "removed stale iceoryx2 resources of dead processes");
        }
        let name = NodeName::new(node_name).map_err(|e| iox_err(node_name, e))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&cfg)
            // Signals are the application's business (tjy launch supervises processes).
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| iox_err(node_name, e))?;
        let root = PathBuf::from(std::ffi::OsStr::from_bytes(cfg.global.root_path().as_bytes()));
        let stale = remove_stale_inboxes(&root, domain);
        if stale > 0 {
            tracing::info!(domain, stale, "removed wake-up inboxes of dead publishers");
        }
        let eventfd_wake = match std::env::var("TJY_SHM_WAKE").as_deref() {
            Err(_) | Ok("" | "eventfd") => true,
            Ok("iceoryx2") => false,
            Ok(other) => {
                return Err(iox_err(domain, format!("TJY_SHM_WAKE={other}: expected eventfd or iceoryx2")));
            }
        };
        Ok(Self { node, config: cfg, domain: domain.into(), root, eventfd_wake })
    }

    fn services(
        &self,
        topic: &str,
        qos: &Qos,
    ) -> Result<
        (
            iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ShmHeader>,
            iceoryx2::service::port_factory::event::PortFactory<Svc>,
        ),
        CreateError,
    > {
        let base = format!("tjy{topic}");
        let name: ServiceName = base.as_str().try_into().map_err(|e| iox_err(topic, e))?;
        let ps = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .user_header::<ShmHeader>()
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .subscriber_max_buffer_size(MAX_BUFFER)
            .subscriber_max_borrowed_samples(MAX_BORROWED)
            .history_size(HISTORY)
            // Reliable topics never overwrite unread samples (the publisher waits instead);
            // best-effort ones let the newest win. All participants of a topic must agree.
            .enable_safe_overflow(!qos.is_reliable())
            .open_or_create()
            .map_err(|e| CreateError::Iceoryx2 {
                topic: topic.into(),
                why: format!("{e:?} (do all participants use the same reliability for this topic?)"),
            })?;
        let ev_name: ServiceName = format!("{base}/_event").as_str().try_into().map_err(|e| iox_err(topic, e))?;
        let ev = self
            .node
            .service_builder(&ev_name)
            .event()
            .max_notifiers(MAX_PUBLISHERS)
            .max_listeners(MAX_SUBSCRIBERS)
            .open_or_create()
            .map_err(|e| iox_err(topic, e))?;
        Ok((ps, ev))
    }

    pub fn publisher(&self, topic: &str, qos: &Qos) -> Result<ShmPublisher, CreateError> {
        let (ps, ev) = self.services(topic, qos)?;
        let publisher = ps
            .publisher_builder()
            .initial_max_slice_len(INITIAL_SLICE)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            // Never block inside iceoryx2: its blocking send waits forever on a subscriber
            // that died with a full buffer, and can report delivery to fewer subscribers
            // than are connected. Reliable topics retry in `send_with` instead.
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| iox_err(topic, e))?;
        let notifier = ev.notifier_builder().create().map_err(|e| iox_err(topic, e))?;
        // Unique per process and publisher; collisions across processes would need the
        // same pid, which cannot coexist.
        let publisher_id = (u64::from(std::process::id()) << 32) | NEXT_PUBLISHER.fetch_add(1, Ordering::Relaxed);
        // Bound before the first send, so a subscriber that learns this id from a sample
        // finds it. Without one (a path too long, or `TJY_SHM_WAKE=iceoryx2`) every
        // wake-up goes through iceoryx2.
        let inbox = if self.eventfd_wake {
            match Inbox::bind(inbox_path(&self.root, &self.domain, publisher_id)) {
                Ok(i) => Some(i),
                Err(e) => {
                    tracing::warn!(topic, "no eventfd wake-ups for this publisher (iceoryx2's are used): {e}");
                    None
                }
            }
        } else {
            None
        };
        let ports = Rc::new(Ports {
            publisher,
            notifier,
            ps,
            ev,
            inbox,
            wakers: RefCell::new(Vec::new()),
            woken: Cell::new((0, 0)),
            served: RefCell::new(Vec::new()),
        });
        if qos.durability == Durability::TransientLocal {
            ports.serve_late_joiners(); // the subscribers there already count as served
            LATCHED.with(|l| l.borrow_mut().push(Rc::downgrade(&ports)));
        }
        Ok(ShmPublisher {
            ports,
            topic: topic.into(),
            seq: Cell::new(0),
            publisher_id,
            reliable: qos.is_reliable(),
            config: self.config.clone(),
        })
    }

    pub fn subscriber<T: RosMessage>(&self, topic: &str, qos: &Qos) -> Result<ShmSubscriber<T>, CreateError> {
        let (ps, ev) = self.services(topic, qos)?;
        let subscriber = ps.subscriber_builder().buffer_size(MAX_BUFFER).create().map_err(|e| iox_err(topic, e))?;
        let listener = ev.listener_builder().create().map_err(|e| iox_err(topic, e))?;
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| iox_err(topic, e))?;
        let wake = Box::new(WakeFd::new().map_err(|e| iox_err(topic, format!("eventfd: {e}")))?);
        let listener_id = listener.id().value();
        let listener = Box::new(listener);
        let waitset = Box::new(waitset);
        // SAFETY: the guards borrow the listener, the eventfd and the wait set, which live
        // in boxes owned by the same subscriber, are never moved out of them or replaced,
        // and are dropped after them (fields drop in declaration order, the attachments
        // first). Moving the subscriber moves the boxes' pointers, not what they point to.
        let (attachment, wake_attachment) = unsafe {
            let w: &'static WaitSet<Svc> = &*std::ptr::from_ref::<WaitSet<Svc>>(&*waitset);
            let l: &'static Listener<Svc> = &*std::ptr::from_ref::<Listener<Svc>>(&*listener);
            let f: &'static WakeFd = &*std::ptr::from_ref::<WakeFd>(&*wake);
            (
                w.attach_notification(l).map_err(|e| iox_err(topic, e))?,
                w.attach_notification(f).map_err(|e| iox_err(topic, e))?,
            )
        };
        Ok(ShmSubscriber {
            _attachment: attachment,
            _wake_attachment: wake_attachment,
            listener,
            wake,
            listener_id,
            root: self.root.clone(),
            domain: self.domain.clone(),
            to_drain: (true, true),
            to_offer: Vec::new(),
            waitset,
            subscriber,
            topic: topic.into(),
            // Samples published before the subscriber joined are the service history:
            // volatile subscribers skip it, transient-local ones take its last `depth`.
            joined_ns: wall_ns(),
            history_depth: if qos.durability == Durability::TransientLocal { qos.depth.max(1) } else { 0 },
            pending: VecDeque::new(),
            last_seq: HashMap::new(),
            _t: PhantomData,
        })
    }
}

/// Remove resources of iceoryx2 nodes whose process died; returns how many nodes.
fn cleanup_stale(cfg: &Config) -> usize {
    let mut cleaned = 0;
    let _ = Node::<Svc>::list(cfg, |state| {
        if let NodeState::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        CallbackProgression::Continue
    });
    cleaned
}

type PsFactory = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ShmHeader>;

/// A publisher's iceoryx2 ports (shared with this thread's latched-publisher list).
struct Ports {
    publisher: IoxPublisher<Svc, [u8], ShmHeader>,
    notifier: Notifier<Svc>,
    ps: PsFactory,
    ev: iceoryx2::service::port_factory::event::PortFactory<Svc>,
    /// Where subscribers offer their eventfds ([`super::wake`]); none if it could not be bound.
    inbox: Option<Inbox>,
    /// The eventfds offered, by the offering subscriber's listener id.
    wakers: RefCell<Vec<(u128, OwnedFd)>>,
    /// Sends whose wake-up went through the eventfds, and through iceoryx2.
    woken: Cell<(u64, u64)>,
    /// Subscriber ids when late joiners were last served (transient-local publishers).
    served: RefCell<Vec<u128>>,
}

impl Ports {
    /// Wakes every listener of the topic: through the eventfds they offered when all of
    /// them have, otherwise (or if a write fails) through iceoryx2's event service, which
    /// reaches them all, and then takes the offers waiting in the inbox (a listener without
    /// an eventfd here is why it notified). Offers of listeners that left are dropped.
    fn wake(&self) -> Result<(), String> {
        let mut ids = [0u128; MAX_SUBSCRIBERS];
        let mut n = 0;
        self.ev.dynamic_config().list_listeners(|d| {
            if n < ids.len() {
                ids[n] = d.listener_id.value();
                n += 1;
            }
            CallbackProgression::Continue
        });
        let rung = {
            let wakers = self.wakers.borrow();
            let fd_of = |id: &u128| wakers.iter().find(|(w, _)| w == id).map(|(_, fd)| fd);
            n > 0
                && ids[..n].iter().all(|id| fd_of(id).is_some())
                && ids[..n].iter().all(|id| fd_of(id).is_some_and(ring))
        };
        let mut wakers = self.wakers.borrow_mut();
        wakers.retain(|(w, _)| ids[..n].contains(w));
        let (e, i) = self.woken.get();
        if rung {
            self.woken.set((e + 1, i));
            return Ok(()); // every listener has an eventfd here: no offer is missing
        }
        self.woken.set((e, i + 1));
        self.notifier.notify().map_err(|e| format!("{e:?}"))?;
        if let Some(inbox) = &self.inbox {
            inbox.collect(|id, fd| {
                wakers.retain(|(w, _)| *w != id);
                wakers.push((id, fd));
            });
        }
        Ok(())
    }

    /// Hand the history to subscribers that joined since the last call, and wake them.
    fn serve_late_joiners(&self) {
        let mut ids = Vec::new();
        self.ps.dynamic_config().list_subscribers(|d| {
            ids.push(d.subscriber_id.value());
            CallbackProgression::Continue
        });
        ids.sort_unstable();
        let mut served = self.served.borrow_mut();
        if *served == ids {
            return;
        }
        let joined = ids.iter().any(|i| !served.contains(i));
        *served = ids;
        if joined {
            if let Err(e) = self.publisher.update_connections() {
                tracing::debug!("iceoryx2 update_connections: {e:?}");
            }
            let _ = self.notifier.notify();
        }
    }
}

thread_local! {
    /// This thread's transient-local publishers. iceoryx2 hands a publisher's history to
    /// a subscriber that joins later only when the publisher next sends or updates its
    /// connections; a latched topic (a map, a fused cloud, `/tf_static`) may never be
    /// sent again. So whenever a port of this thread is used (a subscriber waits, a
    /// publisher sends), the latched publishers serve their late joiners: a node that
    /// keeps working, or waiting for input, answers a respawned subscriber within one
    /// wait of its loop.
    static LATCHED: RefCell<Vec<Weak<Ports>>> = const { RefCell::new(Vec::new()) };
}

fn serve_latched() {
    LATCHED.with(|l| {
        let mut l = l.borrow_mut();
        l.retain(|w| w.strong_count() > 0);
        for p in l.iter().filter_map(Weak::upgrade) {
            p.serve_late_joiners();
        }
    });
}

/// What a send puts in its loan.
enum Payload<'a, F: FnMut(&mut [u8])> {
    /// These bytes (an owned cloud's points, CDR): copied in, in one pass.
    Bytes(&'a [u8]),
    /// Written in place by the producer, into a zeroed loan.
    Fill(F),
}

impl<'a> Payload<'a, fn(&mut [u8])> {
    fn bytes(b: &'a [u8]) -> Self {
        Payload::Bytes(b)
    }
}

pub struct ShmPublisher {
    ports: Rc<Ports>,
    topic: String,
    seq: Cell<u64>,
    publisher_id: u64,
    reliable: bool,
    config: Config,
}

impl ShmPublisher {
    fn perr(&self, e: impl std::fmt::Debug) -> PublishError {
        PublishError::Iceoryx2 { topic: self.topic.clone(), why: format!("{e:?}") }
    }

    fn next_seq(&self) -> u64 {
        let s = self.seq.get() + 1;
        self.seq.set(s);
        s
    }

    /// Loan `len` bytes, let `fill` write them and the header, send, wake subscribers.
    ///
    /// Reliable topics: a send that reached fewer subscribers than are connected (one had
    /// a full buffer) is repeated, with the same sequence number (subscribers drop what
    /// they already have), until all have it or `RELIABLE_RETRY_LIMIT` passes; while it
    /// waits, subscribers of dead processes are cleaned up so they stop counting.
    /// `fill` runs again for each repeat.
    fn send_with<F: FnMut(&mut [u8])>(
        &self,
        len: usize,
        header: impl Fn(&mut ShmHeader),
        mut payload: Payload<'_, F>,
    ) -> Result<(), PublishError> {
        serve_latched();
        let seq = self.next_seq();
        let started = Instant::now();
        let mut backoff = Duration::from_micros(20);
        let mut last_cleanup = Instant::now();
        loop {
            let expected = self.subscriber_count();
            let sample = self.ports.publisher.loan_slice_uninit(len).map_err(|e| self.perr(e))?;
            let mut sample = match &mut payload {
                // One pass: the bytes are copied straight into the loan.
                Payload::Bytes(b) => sample.write_from_slice(b),
                // Zeroing is a memset of fresh memory, not a copy of payload; it keeps
                // `fill` safe.
                Payload::Fill(fill) => {
                    let mut sample = sample.write_from_fn(|_| 0u8);
                    fill(sample.payload_mut());
                    sample
                }
            };
            let h = sample.user_header_mut();
            header(h);
            h.publisher_id = self.publisher_id;
            h.seq = seq;
            h.publish_ns = wall_ns();
            let delivered = sample.send().map_err(|e| self.perr(e))?;
            self.ports.wake().map_err(|e| self.perr(e))?;
            if !self.reliable || delivered >= expected {
                return Ok(());
            }
            if last_cleanup.elapsed() > Duration::from_millis(100) {
                cleanup_stale(&self.config);
                last_cleanup = Instant::now();
            }
            if started.elapsed() > RELIABLE_RETRY_LIMIT {
                tracing::warn!(topic = %self.topic, seq, delivered, expected,
                    "reliable sample not delivered to every subscriber within {RELIABLE_RETRY_LIMIT:?}");
                return Ok(());
            }
            std::thread::sleep(backoff);
            backoff = (backoff * 2).min(Duration::from_millis(5));
        }
    }

    pub fn publish<T: RosMessage>(&self, msg: &T) -> Result<(), PublishError> {
        if let Some(cloud) = (msg as &dyn std::any::Any).downcast_ref::<PointCloud2>() {
            if let Ok(meta) = ShmCloudMeta::from_cloud(cloud) {
                // An owned cloud must be copied into shared memory once; clouds built with
                // `publish_cloud_with` skip even that.
                note_copy(cloud.data.len());
                return self.send_with(
                    cloud.data.len(),
                    |h| {
                        h.kind = kind::CLOUD;
                        h.cloud = meta;
                    },
                    Payload::bytes(&cloud.data),
                );
            }
            // Metadata too large for the fixed header: fall through to CDR.
        }
        let bytes = msg.to_cdr();
        note_copy(bytes.len()); // serialisation
        note_copy(bytes.len()); // into the loan
        self.send_with(bytes.len(), |h| h.kind = kind::CDR, Payload::bytes(&bytes))
    }

    /// Pre-encoded CDR (with its encapsulation header), sent as it is.
    pub fn publish_cdr(&self, cdr: &[u8]) -> Result<(), PublishError> {
        note_copy(cdr.len()); // into the loan
        self.send_with(cdr.len(), |h| h.kind = kind::CDR, Payload::bytes(cdr))
    }

    pub fn publish_cloud_with(
        &self,
        meta: &PointCloud2,
        len: usize,
        fill: impl FnMut(&mut [u8]),
    ) -> Result<(), PublishError> {
        let m = ShmCloudMeta::from_cloud(meta)
            .map_err(|e| PublishError::Iceoryx2 { topic: self.topic.clone(), why: e.to_string() })?;
        self.send_with(
            len,
            |h| {
                h.kind = kind::CLOUD;
                h.cloud = m;
            },
            Payload::Fill(fill),
        )
    }

    pub fn subscriber_count(&self) -> usize {
        self.ports.ps.dynamic_config().number_of_subscribers()
    }

    /// Sends so far whose subscribers were woken through their eventfds, and through
    /// iceoryx2's event service ([`super::wake`]).
    pub fn wake_counts(&self) -> (u64, u64) {
        self.ports.woken.get()
    }
}

/// A PointCloud2 still in the publisher's shared memory.
pub struct ShmCloudSample {
    sample: IoxSample<Svc, [u8], ShmHeader>,
    meta: PointCloud2,
}

impl ShmCloudSample {
    pub fn view(&self) -> PointCloud2View<'_> {
        PointCloud2View::trusted(&self.meta, self.sample.payload())
    }

    pub fn to_owned_cloud(&self) -> PointCloud2 {
        note_copy(self.sample.payload().len());
        PointCloud2 { data: self.sample.payload().to_vec(), ..self.meta.clone() }
    }
}

pub struct ShmSubscriber<T: RosMessage> {
    /// The listener's attachment to the wait set, made once: detaching after every wait
    /// (an `epoll_ctl`) and draining the wake-up in the callback put ~13 µs between the
    /// wake-up and the sample. It borrows the two boxes below, so it is declared (and
    /// dropped) first; it is never read, only held.
    _attachment: WaitSetGuard<'static, 'static, Svc>,
    /// The eventfd's attachment, made once as well (it borrows `wake`).
    _wake_attachment: WaitSetGuard<'static, 'static, Svc>,
    listener: Box<Listener<Svc>>,
    /// Woken by publishers that hold it ([`super::wake`]); offered to each publisher
    /// whose first sample this subscriber takes.
    wake: Box<WakeFd>,
    listener_id: u128,
    root: PathBuf,
    domain: String,
    /// Which wake-up sources (listener, eventfd) to drain before the next wait: those
    /// that woke the last one (each drain is a syscall or two per message).
    to_drain: (bool, bool),
    /// Publishers seen for the first time, to be offered the eventfd before the next
    /// wait, with the tries made so far.
    to_offer: Vec<(u64, u32)>,
    waitset: Box<WaitSet<Svc>>,
    subscriber: IoxSubscriber<Svc, [u8], ShmHeader>,
    topic: String,
    joined_ns: i64,
    history_depth: usize,
    /// History taken out of shared memory (owned, so it does not hold iceoryx2 loans).
    pending: VecDeque<Event<T>>,
    /// Newest sequence number seen per publisher (drops repeats of retried sends).
    last_seq: HashMap<u64, u64>,
    _t: PhantomData<T>,
}

impl<T: RosMessage> ShmSubscriber<T> {
    fn rerr(&self, e: impl std::fmt::Debug) -> RecvError {
        RecvError::Iceoryx2 { topic: self.topic.clone(), why: format!("{e:?}") }
    }

    fn malformed(&self, why: String) -> Event<T> {
        Event::Malformed(Malformed { topic: self.topic.clone(), type_name: T::DESCRIPTOR.ros_name(), why })
    }

    fn convert(&self, sample: IoxSample<Svc, [u8], ShmHeader>) -> Event<T> {
        let h = *sample.user_header();
        let info = SampleInfo { seq: h.seq, sent_ns: h.publish_ns, received_ns: wall_ns() };
        match h.kind {
            kind::CLOUD if std::any::TypeId::of::<T>() == std::any::TypeId::of::<PointCloud2>() => {
                let meta = match h.cloud.to_meta_cloud() {
                    Ok(m) => m,
                    Err(e) => return self.malformed(e.to_string()),
                };
                let c = &meta;
                if let Err(e) = tjy_msgs::pointcloud::validate_layout(
                    c.height,
                    c.width,
                    &c.fields,
                    c.is_bigendian,
                    c.point_step,
                    c.row_step,
                    sample.payload().len(),
                ) {
                    return self.malformed(e.to_string());
                }
                let body: Body<PointCloud2> = Body::ShmCloud(Box::new(ShmCloudSample { sample, meta }));
                match super::cast_box::<Body<PointCloud2>, Body<T>>(body) {
                    Ok(body) => Event::Message(Sample { body, info }),
                    Err(_) => self.malformed("internal: cloud body for a non-cloud type".into()),
                }
            }
            kind::CDR => {
                note_copy(sample.payload().len()); // deserialisation
                match T::from_cdr(sample.payload()) {
                    Ok(m) => match check_message(&self.topic, &m) {
                        Ok(()) => Event::Message(Sample { body: Body::Owned(m), info }),
                        Err(e) => Event::Malformed(e),
                    },
                    Err(e) => self.malformed(e.to_string()),
                }
            }
            other => self.malformed(format!("sample kind {other} cannot be read as {}", T::DESCRIPTOR.name)),
        }
    }

    /// The next sample already delivered to this subscriber (history first), if any.
    fn take(&mut self) -> Result<Option<Event<T>>, RecvError> {
        while let Some(sample) = self.subscriber.receive().map_err(|e| self.rerr(e))? {
            let h = sample.user_header();
            let (publisher_id, seq, history) = (h.publisher_id, h.seq, h.publish_ns < self.joined_ns);
            let last = self.last_seq.entry(publisher_id).or_insert_with(|| {
                self.to_offer.push((publisher_id, 0));
                0
            });
            if seq <= *last {
                continue; // a repeat of a retried reliable send
            }
            *last = seq;
            if history {
                if self.history_depth > 0 {
                    let ev = match self.convert(sample) {
                        Event::Message(s) => {
                            let info = s.info;
                            Event::Message(Sample { body: Body::Owned(s.into_owned()), info })
                        }
                        m => m,
                    };
                    self.pending.push_back(ev);
                    while self.pending.len() > self.history_depth {
                        self.pending.pop_front();
                    }
                }
                continue;
            }
            if let Some(first) = self.pending.pop_front() {
                let live = self.convert(sample);
                self.pending.push_back(live);
                return Ok(Some(first));
            }
            return Ok(Some(self.convert(sample)));
        }
        Ok(self.pending.pop_front())
    }

    /// Hands the eventfd to publishers seen for the first time (off the path from a
    /// wake-up to its sample: only before blocking). A publisher without an inbox (another
    /// program's, or one whose inbox could not be bound) keeps waking through iceoryx2.
    fn offer_wake(&mut self) {
        for (id, tries) in std::mem::take(&mut self.to_offer) {
            let path = inbox_path(&self.root, &self.domain, id);
            match self.wake.offer(&path, self.listener_id) {
                Ok(()) => {}
                // The inbox's queue is full (many subscribers joining at once): again
                // before the next wait, a few times.
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock && tries < OFFER_TRIES => {
                    self.to_offer.push((id, tries + 1));
                }
                Err(e) => tracing::debug!(topic = %self.topic, publisher = id, "eventfd not offered: {e}"),
            }
        }
    }

    /// Waits on the wait set for the next sample. After a wake-up the sample is read
    /// first; the wake-ups are drained only when nothing is left to read, and then the
    /// subscriber looks once more before it blocks (a sample sent between the look and
    /// the drain has its wake-up after the drain, so the wait returns for it).
    pub fn next_event(&mut self, timeout: Duration) -> Result<Option<Event<T>>, RecvError> {
        let deadline = Instant::now() + timeout;
        loop {
            serve_latched();
            if let Some(ev) = self.take()? {
                return Ok(Some(ev));
            }
            // Drain what woke the last wait (both at first, or after a timeout): a source
            // left undrained only wakes the next wait at once, which then drains it.
            let (listener, wake) = std::mem::replace(&mut self.to_drain, (false, false));
            if listener {
                let _ = self.listener.try_wait(|_| {});
            }
            if wake {
                self.wake.drain();
            }
            if let Some(ev) = self.take()? {
                return Ok(Some(ev));
            }
            self.offer_wake();
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            let mut fired = (false, false);
            let (l, w) = (&self._attachment, &self._wake_attachment);
            self.waitset
                .wait_and_process_once_with_timeout(
                    |id| {
                        fired.0 |= id.has_event_from(l);
                        fired.1 |= id.has_event_from(w);
                        CallbackProgression::Continue
                    },
                    left,
                )
                .map_err(|e| self.rerr(e))?;
            self.to_drain = if fired == (false, false) { (true, true) } else { fired };
        }
    }
}

/// Remove every file of a tjy shm domain (tests and `tjy` tools use this to leave no
/// state behind). Files live in /dev/shm and iceoryx2's root path under the domain prefix.
pub fn remove_domain_files(domain: &str) {
    let prefix = format!("tjy_{domain}_");
    let roots = [std::path::PathBuf::from("/dev/shm"), std::env::temp_dir().join("iceoryx2")];
    for root in roots {
        remove_prefixed(&root, &prefix);
    }
}

fn remove_prefixed(dir: &std::path::Path, prefix: &str) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    for e in rd.flatten() {
        let p = e.path();
        let name = e.file_name().to_string_lossy().into_owned();
        if p.is_dir() {
            remove_prefixed(&p, prefix);
        } else if name.starts_with(prefix) {
            let _ = std::fs::remove_file(&p);
        }
    }
}

/// The topics with a live iceoryx2 service in a tjy shm domain (services carry no type).
pub fn list_topics(domain: &str) -> Result<Vec<String>, CreateError> {
    let cfg = config_for(domain)?;
    let mut out = Vec::new();
    Svc::list(&cfg, |s| {
        let name = s.static_details.name().as_str().to_string();
        if let Some(t) = name.strip_prefix("tjy") {
            if !t.ends_with("/_event") {
                out.push(t.to_string());
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| iox_err(domain, e))?;
    out.sort();
    out.dedup();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tjy_msgs::types::std_msgs::StringMsg;

    fn text(e: Option<Event<StringMsg>>) -> String {
        match e {
            Some(Event::Message(s)) => s.into_owned().data,
            other => panic!("expected a message, got {:?}", other.map(|_| "another event")),
        }
    }

    /// The first send to a subscriber goes through iceoryx2; once it has offered its
    /// eventfd the wake-ups go through that, a blocked subscriber returns for them, and a
    /// subscriber that joins later (no offer yet) makes the publisher fall back until it
    /// has offered too. Nothing is lost on the way.
    #[test]
    fn eventfd_wakeups_take_over_and_fall_back_for_a_newcomer() {
        let domain = format!("wake{}", std::process::id());
        let ctx = ShmContext::new("wake_sub", &domain).unwrap();
        let qos = Qos::reliable(4);
        let mut a = ctx.subscriber::<StringMsg>("/wake_test", &qos).unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let (go_tx, go_rx) = std::sync::mpsc::channel::<()>();
        let d = domain.clone();
        let publisher = std::thread::spawn(move || {
            let ctx = ShmContext::new("wake_pub", &d).unwrap();
            let p = ctx.publisher("/wake_test", &Qos::reliable(4)).unwrap();
            while p.subscriber_count() < 1 {
                std::thread::sleep(Duration::from_millis(5));
            }
            for i in 0..4 {
                // Each send after the subscriber has had time to take the last and block.
                go_rx.recv().unwrap();
                std::thread::sleep(Duration::from_millis(100));
                p.publish(&StringMsg { data: format!("m{i}") }).unwrap();
                tx.send(p.wake_counts()).unwrap();
            }
            go_rx.recv().unwrap();
            p.publish(&StringMsg { data: "m4".into() }).unwrap();
            tx.send(p.wake_counts()).unwrap();
            go_rx.recv().unwrap();
            p.publish(&StringMsg { data: "m5".into() }).unwrap();
            tx.send(p.wake_counts()).unwrap();
        });
        let long = Duration::from_secs(20);
        let mut counts = Vec::new();
        for i in 0..4 {
            go_tx.send(()).unwrap();
            let t = Instant::now();
            assert_eq!(text(a.next_event(long).unwrap()), format!("m{i}"));
            assert!(t.elapsed() < Duration::from_secs(10), "the wait returned for the sample, not its timeout");
            counts.push(rx.recv().unwrap());
        }
        // m0: no offer yet; m1: the offer arrives with it; m2, m3: through the eventfd.
        // (Exactly so unless the subscriber took over 100 ms to block after a sample: then
        // the eventfd takes over one send later.)
        assert_eq!(counts[0], (0, 1));
        assert!(counts[3].0 >= 1, "{counts:?}");
        assert_eq!(counts[3].0 + counts[3].1, 4);
        // A newcomer that has not offered: the publisher falls back so that both wake.
        let mut b = ctx.subscriber::<StringMsg>("/wake_test", &qos).unwrap();
        go_tx.send(()).unwrap();
        assert_eq!(text(a.next_event(long).unwrap()), "m4");
        assert_eq!(text(b.next_event(long).unwrap()), "m4");
        assert_eq!(rx.recv().unwrap(), (counts[3].0, counts[3].1 + 1), "the newcomer forced iceoryx2's wake-up");
        // Nothing more for a (its wait times out).
        assert!(a.next_event(Duration::from_millis(50)).unwrap().is_none());
        go_tx.send(()).unwrap();
        assert_eq!(text(b.next_event(long).unwrap()), "m5");
        assert_eq!(text(a.next_event(long).unwrap()), "m5");
        let last = rx.recv().unwrap();
        publisher.join().unwrap();
        remove_domain_files(&domain);
        // b offers its eventfd only before it blocks, which it may not have done before m5
        // was sent; either way m5 reached both.
        assert_eq!(last.0 + last.1, 6, "{last:?}");
    }
}
