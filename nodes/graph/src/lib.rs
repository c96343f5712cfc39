//! `tjy_graph`: the runtime every tjyroad node uses. A [`Node`] has a name, namespace,
//! typed parameters, an injected clock and a tracing span, and makes [`Publisher`]s and
//! [`Subscriber`]s over DDS (ROS 2 wire compatible), iceoryx2 (zero-copy shared memory)
//! or in-process `Arc` hand-off, chosen per graph or per topic by the [`GraphContext`].

pub mod affinity;
pub mod alloc;
pub mod bag;
pub mod clock;
pub mod context;
pub mod latency;
pub mod launch;
pub mod node;
pub mod params;
pub mod qos;
pub mod ready;
pub mod testing;
pub mod transport;

pub use clock::{Clock, ManualClock, SystemClock};
pub use context::{GraphContext, GraphContextBuilder};
pub use node::{Node, NodeBuilder};
pub use params::{ParamError, Params};
pub use qos::{Durability, Qos, Reliability};
pub use transport::{
    payload_copies, Backend, CreateError, DdsConfig, Event, Malformed, PublishError, Publisher, RecvError, Sample,
    SampleInfo, Subscriber, SubscriberStats,
};
