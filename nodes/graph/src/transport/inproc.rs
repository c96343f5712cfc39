//! In-process transport: publishers hand `Arc<T>` to each subscriber's queue; nothing
//! is copied or serialised (what ROS 2 component containers do with intra-process
//! communication).
//!
//! Reliable topics give each subscriber a bounded queue and make the publisher wait
//! when it is full (no loss); best-effort topics drop the oldest. Transient-local topics
//! keep the last `depth` messages for late joiners.

use super::{check_message, Event, Sample, SampleInfo};
use crate::clock::wall_ns;
use crate::qos::{Durability, Qos};
use crate::transport::{Body, CreateError, PublishError};
use std::any::{Any, TypeId};
use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex, Weak};
use std::time::{Duration, Instant};
use tjy_msgs::RosMessage;

/// How long a reliable publisher waits on one full subscriber queue before it gives up
/// on that subscriber for this message (a stuck subscriber must not stall the graph).
const RELIABLE_BLOCK_LIMIT: Duration = Duration::from_secs(10);

struct Queue<T> {
    items: Mutex<VecDeque<(u64, i64, Arc<T>)>>,
    cond: Condvar,
    depth: usize,
    reliable: bool,
}

struct TopicState<T> {
    subs: Vec<Weak<Queue<T>>>,
    history: VecDeque<(u64, i64, Arc<T>)>,
    history_depth: usize,
    next_seq: u64,
}

struct Topic {
    type_id: TypeId,
    type_name: String,
    state: Box<dyn Any + Send + Sync>,
}

/// The in-process bus: one per process (or per test), shared by all nodes composed in it.
#[derive(Default, Clone)]
pub struct InprocBus {
    topics: Arc<Mutex<HashMap<String, Topic>>>,
}

impl std::fmt::Debug for InprocBus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("InprocBus")
    }
}

impl InprocBus {
    pub fn new() -> Self {
        Self::default()
    }

    fn topic_state<T: RosMessage>(&self, topic: &str, qos: &Qos) -> Result<Arc<Mutex<TopicState<T>>>, CreateError> {
        let mut topics = self.topics.lock().unwrap_or_else(|e| e.into_inner());
        let entry = topics.entry(topic.to_string()).or_insert_with(|| Topic {
            type_id: TypeId::of::<T>(),
            type_name: T::DESCRIPTOR.ros_name(),
            state: Box::new(Arc::new(Mutex::new(TopicState::<T> {
                subs: Vec::new(),
                history: VecDeque::new(),
                history_depth: 0,
                next_seq: 1,
            }))),
        });
        if entry.type_id != TypeId::of::<T>() {
            return Err(CreateError::TypeMismatch {
                topic: topic.into(),
                existing: entry.type_name.clone(),
                requested: T::DESCRIPTOR.ros_name(),
            });
        }
        let state = entry.state.downcast_ref::<Arc<Mutex<TopicState<T>>>>().cloned().ok_or_else(|| {
            CreateError::TypeMismatch {
                topic: topic.into(),
                existing: entry.type_name.clone(),
                requested: T::DESCRIPTOR.ros_name(),
            }
        })?;
        if qos.durability == Durability::TransientLocal {
            let mut st = state.lock().unwrap_or_else(|e| e.into_inner());
            st.history_depth = st.history_depth.max(qos.depth);
        }
        Ok(state)
    }

    pub fn publisher<T: RosMessage>(&self, topic: &str, qos: &Qos) -> Result<InprocPublisher<T>, CreateError> {
        Ok(InprocPublisher { state: self.topic_state::<T>(topic, qos)?, topic: topic.into() })
    }

    pub fn subscriber<T: RosMessage>(&self, topic: &str, qos: &Qos) -> Result<InprocSubscriber<T>, CreateError> {
        let state = self.topic_state::<T>(topic, qos)?;
        let queue = Arc::new(Queue {
            items: Mutex::new(VecDeque::new()),
            cond: Condvar::new(),
            depth: qos.depth.max(1),
            reliable: qos.is_reliable(),
        });
        {
            let mut st = state.lock().unwrap_or_else(|e| e.into_inner());
            if qos.durability == Durability::TransientLocal {
                let mut q = queue.items.lock().unwrap_or_else(|e| e.into_inner());
                let skip = st.history.len().saturating_sub(qos.depth);
                q.extend(st.history.iter().skip(skip).cloned());
            }
            st.subs.retain(|w| w.strong_count() > 0);
            st.subs.push(Arc::downgrade(&queue));
        }
        Ok(InprocSubscriber { queue, topic: topic.into() })
    }
}

pub struct InprocPublisher<T> {
    state: Arc<Mutex<TopicState<T>>>,
    topic: String,
}

impl<T: RosMessage> InprocPublisher<T> {
    pub fn publish(&self, msg: Arc<T>) -> Result<(), PublishError> {
        let sent_ns = wall_ns();
        let (seq, queues) = {
            let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
            let seq = st.next_seq;
            st.next_seq += 1;
            if st.history_depth > 0 {
                st.history.push_back((seq, sent_ns, msg.clone()));
                while st.history.len() > st.history_depth {
                    st.history.pop_front();
                }
            }
            st.subs.retain(|w| w.strong_count() > 0);
            (seq, st.subs.iter().filter_map(Weak::upgrade).collect::<Vec<_>>())
        };
        for q in queues {
            let mut items = q.items.lock().unwrap_or_else(|e| e.into_inner());
            if q.reliable {
                let deadline = Instant::now() + RELIABLE_BLOCK_LIMIT;
                while items.len() >= q.depth {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        tracing::warn!(topic = %self.topic, "subscriber queue full for {RELIABLE_BLOCK_LIMIT:?}; dropping its oldest message");
                        items.pop_front();
                        break;
                    }
                    items = q.cond.wait_timeout(items, left).unwrap_or_else(|e| e.into_inner()).0;
                }
            } else {
                while items.len() >= q.depth {
                    items.pop_front();
                }
            }
            items.push_back((seq, sent_ns, msg.clone()));
            q.cond.notify_all();
        }
        Ok(())
    }

    pub fn subscriber_count(&self) -> usize {
        let st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        st.subs.iter().filter(|w| w.strong_count() > 0).count()
    }
}

pub struct InprocSubscriber<T> {
    queue: Arc<Queue<T>>,
    topic: String,
}

impl<T: RosMessage> InprocSubscriber<T> {
    pub fn next_event(&mut self, timeout: Duration) -> Option<Event<T>> {
        let deadline = Instant::now() + timeout;
        let mut items = self.queue.items.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if let Some((seq, sent_ns, msg)) = items.pop_front() {
                // Wake a reliable publisher waiting for room.
                self.queue.cond.notify_all();
                drop(items);
                let info = SampleInfo { seq, sent_ns, received_ns: wall_ns() };
                return Some(match check_message(&self.topic, &*msg) {
                    Ok(()) => Event::Message(Sample { body: Body::Shared(msg), info }),
                    Err(m) => Event::Malformed(m),
                });
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return None;
            }
            items = self.queue.cond.wait_timeout(items, left).unwrap_or_else(|e| e.into_inner()).0;
        }
    }
}
