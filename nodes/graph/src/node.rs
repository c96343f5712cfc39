//! Nodes: a name and namespace, typed parameters, an injected clock, a `tracing` span,
//! and publishers/subscribers on whichever transport the context picks per topic.

use crate::clock::Clock;
use crate::context::GraphContext;
use crate::params::{ParamError, Params};
use crate::qos::Qos;
use crate::ready::Readiness;
use crate::transport::shm::ShmContext;
use crate::transport::{Backend, CreateError, PubInner, Publisher, SubInner, Subscriber, SubscriberStats};
use serde::de::DeserializeOwned;
use std::cell::OnceCell;
use std::collections::HashMap;
use std::sync::Arc;
use tjy_msgs::RosMessage;

/// Builds a [`Node`].
#[derive(Debug)]
pub struct NodeBuilder {
    ctx: GraphContext,
    name: String,
    namespace: String,
    params: Params,
    remaps: HashMap<String, String>,
    clock: Option<Arc<dyn Clock>>,
}

impl NodeBuilder {
    pub(crate) fn new(ctx: GraphContext, name: &str) -> Self {
        Self {
            ctx,
            name: name.into(),
            namespace: "/".into(),
            params: Params::new(),
            remaps: HashMap::new(),
            clock: None,
        }
    }

    pub fn namespace(mut self, ns: &str) -> Self {
        self.namespace = if ns.starts_with('/') { ns.to_string() } else { format!("/{ns}") };
        self
    }

    pub fn params(mut self, p: Params) -> Self {
        self.params = p;
        self
    }

    /// Remap a topic: `from` and `to` are resolved like any topic name of this node.
    pub fn remap(mut self, from: &str, to: &str) -> Self {
        self.remaps.insert(from.into(), to.into());
        self
    }

    pub fn clock(mut self, c: Arc<dyn Clock>) -> Self {
        self.clock = Some(c);
        self
    }

    pub fn build(self) -> Result<Node, CreateError> {
        validate_name_token(&self.name).map_err(|why| CreateError::TopicName { topic: self.name.clone(), why })?;
        let fqn = format!("{}/{}", self.namespace.trim_end_matches('/'), self.name);
        let mut node = Node {
            ready: Arc::new(Readiness::new(self.ctx.ready_dir(), &fqn)),
            clock: self.clock.unwrap_or_else(|| self.ctx.clock()),
            span: tracing::info_span!("node", name = %self.name, ns = %self.namespace),
            ctx: self.ctx,
            name: self.name,
            namespace: self.namespace.trim_end_matches('/').to_string(),
            params: self.params,
            remaps: HashMap::new(),
            shm: OnceCell::new(),
            ros: OnceCell::new(),
        };
        for (from, to) in self.remaps {
            let f = node.resolve_raw(&from)?;
            let t = node.resolve_raw(&to)?;
            node.remaps.insert(f, t);
        }
        Ok(node)
    }
}

/// A node of the graph. Not `Send`: create it in the thread that runs it (iceoryx2 ports
/// belong to one thread).
pub struct Node {
    ctx: GraphContext,
    name: String,
    /// Without trailing slash; "" for the root namespace.
    namespace: String,
    params: Params,
    remaps: HashMap<String, String>,
    clock: Arc<dyn Clock>,
    span: tracing::Span,
    shm: OnceCell<ShmContext>,
    ros: OnceCell<ros2_client::Node>,
    ready: Arc<Readiness>,
}

impl std::fmt::Debug for Node {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Node({})", self.fully_qualified_name())
    }
}

pub(crate) fn validate_name_token(s: &str) -> Result<(), String> {
    if s.is_empty() {
        return Err("empty".into());
    }
    if s.starts_with(|c: char| c.is_ascii_digit()) {
        return Err("must not start with a digit".into());
    }
    if let Some(c) = s.chars().find(|c| !(c.is_ascii_alphanumeric() || *c == '_')) {
        return Err(format!("character '{c}' is not allowed (letters, digits, '_')"));
    }
    Ok(())
}

/// ROS name resolution: `~/x` is private to the node, `/x` absolute, `x` relative to the
/// namespace (`namespace` without trailing slash, "" for the root).
pub(crate) fn resolve_topic_name(namespace: &str, node: &str, topic: &str) -> Result<String, CreateError> {
    let bad = |why: String| CreateError::TopicName { topic: topic.into(), why };
    let full = if let Some(rest) = topic.strip_prefix("~/") {
        format!("{namespace}/{node}/{rest}")
    } else if topic.starts_with('/') {
        topic.to_string()
    } else {
        format!("{namespace}/{topic}")
    };
    if full.ends_with('/') || full.contains("//") {
        return Err(bad("empty name token ('//' or trailing '/')".into()));
    }
    for tok in full.split('/').skip(1) {
        validate_name_token(tok).map_err(|why| bad(format!("token '{tok}': {why}")))?;
    }
    Ok(full)
}

impl Node {
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn namespace(&self) -> &str {
        if self.namespace.is_empty() {
            "/"
        } else {
            &self.namespace
        }
    }

    pub fn fully_qualified_name(&self) -> String {
        format!("{}/{}", self.namespace, self.name)
    }

    pub fn context(&self) -> &GraphContext {
        &self.ctx
    }

    pub fn clock(&self) -> &Arc<dyn Clock> {
        &self.clock
    }

    pub fn now_ns(&self) -> i64 {
        self.clock.now_ns()
    }

    /// The span every log line of this node should be in.
    pub fn span(&self) -> &tracing::Span {
        &self.span
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// All parameters as the node's typed `Config`.
    pub fn config<C: DeserializeOwned>(&self) -> Result<C, ParamError> {
        self.params.to_config(&self.fully_qualified_name())
    }

    pub fn param<T: DeserializeOwned>(&self, name: &str) -> Result<Option<T>, ParamError> {
        self.params.get(&self.fully_qualified_name(), name)
    }

    fn resolve_raw(&self, topic: &str) -> Result<String, CreateError> {
        resolve_topic_name(&self.namespace, &self.name, topic)
    }

    /// The fully qualified topic name after namespace resolution and remapping.
    pub fn resolve(&self, topic: &str) -> Result<String, CreateError> {
        let full = self.resolve_raw(topic)?;
        Ok(self.remaps.get(&full).cloned().unwrap_or(full))
    }

    fn shm(&self) -> Result<&ShmContext, CreateError> {
        if let Some(s) = self.shm.get() {
            return Ok(s);
        }
        let iox_name = self.fully_qualified_name();
        let s = ShmContext::new(&iox_name, self.ctx.shm_domain())?;
        Ok(self.shm.get_or_init(|| s))
    }

    fn ros(&self) -> Result<&ros2_client::Node, CreateError> {
        if let Some(n) = self.ros.get() {
            return Ok(n);
        }
        let n = self.ctx.dds()?.ros_node(self.namespace(), &self.name)?;
        Ok(self.ros.get_or_init(|| n))
    }

    pub fn publisher<T: RosMessage>(&self, topic: &str, qos: Qos) -> Result<Publisher<T>, CreateError> {
        let topic = self.resolve(topic)?;
        let backend = self.ctx.backend_for(&topic);
        let inner = match backend {
            Backend::Inproc => PubInner::Inproc(self.ctx.inproc().publisher::<T>(&topic, &qos)?),
            Backend::Iceoryx2 => PubInner::Shm(self.shm()?.publisher(&topic, &qos)?),
            Backend::Dds => PubInner::Dds(self.ctx.dds()?.publisher::<T>(self.ros()?, &topic, &qos)?),
        };
        tracing::debug!(parent: &self.span, %topic, %backend, ty = T::DESCRIPTOR.name, "publisher");
        Ok(Publisher { inner, topic, ready: self.ready.clone() })
    }

    pub fn subscriber<T: RosMessage>(&self, topic: &str, qos: Qos) -> Result<Subscriber<T>, CreateError> {
        let topic = self.resolve(topic)?;
        let backend = self.ctx.backend_for(&topic);
        let inner = match backend {
            Backend::Inproc => SubInner::Inproc(self.ctx.inproc().subscriber::<T>(&topic, &qos)?),
            Backend::Iceoryx2 => SubInner::Shm(self.shm()?.subscriber::<T>(&topic, &qos)?),
            Backend::Dds => SubInner::Dds(self.ctx.dds()?.subscriber::<T>(self.ros()?, &topic, &qos)?),
        };
        tracing::debug!(parent: &self.span, %topic, %backend, ty = T::DESCRIPTOR.name, "subscriber");
        self.ready.subscribed(&topic);
        Ok(Subscriber { inner, topic, stats: SubscriberStats::default(), ready: self.ready.clone() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transport::Backend;

    #[test]
    fn topic_names_resolve_like_ros() {
        let ctx = GraphContext::with_backend(Backend::Inproc);
        let n = ctx.node("ingest").namespace("/ips2").remap("/ips2/scan/left", "/scanner/left").build().unwrap();
        assert_eq!(n.resolve("cloud").unwrap(), "/ips2/cloud");
        assert_eq!(n.resolve("/lidar/cloud").unwrap(), "/lidar/cloud");
        assert_eq!(n.resolve("~/status").unwrap(), "/ips2/ingest/status");
        assert_eq!(n.resolve("scan/left").unwrap(), "/scanner/left");
        assert!(n.resolve("bad//name").is_err());
        assert!(n.resolve("9lives").is_err());
        assert!(n.resolve("sp ace").is_err());
    }
}
