//! The graph context: which transport each topic uses, the in-process bus, the shared
//! DDS participant, the shared-memory domain, and the clock nodes get by default.

use crate::clock::{Clock, SystemClock};
use crate::node::NodeBuilder;
use crate::transport::dds::DdsContext;
use crate::transport::inproc::InprocBus;
use crate::transport::{Backend, CreateError, DdsConfig};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

struct Inner {
    default_backend: Backend,
    topic_backends: HashMap<String, Backend>,
    inproc: InprocBus,
    dds_config: DdsConfig,
    dds: OnceLock<Result<DdsContext, String>>,
    shm_domain: String,
    clock: Arc<dyn Clock>,
    ready_dir: Option<PathBuf>,
}

/// Shared by every node of a process (cheap to clone).
#[derive(Clone)]
pub struct GraphContext {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for GraphContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GraphContext(default {}, shm domain {})", self.inner.default_backend, self.inner.shm_domain)
    }
}

/// Builds a [`GraphContext`].
#[derive(Debug)]
pub struct GraphContextBuilder {
    default_backend: Backend,
    topic_backends: HashMap<String, Backend>,
    dds_config: DdsConfig,
    shm_domain: String,
    clock: Arc<dyn Clock>,
    ready_dir: Option<PathBuf>,
}

impl GraphContextBuilder {
    pub fn backend(mut self, b: Backend) -> Self {
        self.default_backend = b;
        self
    }

    /// Carry one (fully resolved) topic over another transport than the default.
    pub fn topic_backend(mut self, topic: &str, b: Backend) -> Self {
        self.topic_backends.insert(topic.to_string(), b);
        self
    }

    pub fn dds_config(&self) -> &DdsConfig {
        &self.dds_config
    }

    pub fn dds(mut self, cfg: DdsConfig) -> Self {
        self.dds_config = cfg;
        self
    }

    /// Shared-memory domain: graphs with different domains never see each other's
    /// iceoryx2 services. Defaults to `$TJY_SHM_DOMAIN` or `default`.
    pub fn shm_domain(mut self, d: &str) -> Self {
        self.shm_domain = d.to_string();
        self
    }

    pub fn clock(mut self, c: Arc<dyn Clock>) -> Self {
        self.clock = c;
        self
    }

    /// Where nodes report that they are ready (see [`crate::ready`]); defaults to
    /// `$TJY_READY_DIR`, none when unset.
    pub fn ready_dir(mut self, dir: Option<PathBuf>) -> Self {
        self.ready_dir = dir;
        self
    }

    pub fn build(self) -> GraphContext {
        crate::alloc::tune_for_large_messages();
        GraphContext {
            inner: Arc::new(Inner {
                default_backend: self.default_backend,
                topic_backends: self.topic_backends,
                inproc: InprocBus::new(),
                dds_config: self.dds_config,
                dds: OnceLock::new(),
                shm_domain: self.shm_domain,
                clock: self.clock,
                ready_dir: self.ready_dir,
            }),
        }
    }
}

impl GraphContext {
    pub fn builder() -> GraphContextBuilder {
        let mut dds_config = DdsConfig::default();
        if let Some(d) = std::env::var("ROS_DOMAIN_ID").ok().and_then(|v| v.parse().ok()) {
            dds_config.domain_id = d;
        }
        GraphContextBuilder {
            default_backend: Backend::Dds,
            topic_backends: HashMap::new(),
            dds_config,
            shm_domain: std::env::var("TJY_SHM_DOMAIN").unwrap_or_else(|_| "default".into()),
            clock: Arc::new(SystemClock),
            ready_dir: std::env::var_os(crate::ready::READY_DIR_ENV).map(PathBuf::from),
        }
    }

    /// A context using `backend` for every topic, other settings default.
    pub fn with_backend(backend: Backend) -> Self {
        Self::builder().backend(backend).build()
    }

    pub fn node(&self, name: &str) -> NodeBuilder {
        NodeBuilder::new(self.clone(), name)
    }

    pub fn backend_for(&self, topic: &str) -> Backend {
        self.inner.topic_backends.get(topic).copied().unwrap_or(self.inner.default_backend)
    }

    pub fn default_backend(&self) -> Backend {
        self.inner.default_backend
    }

    pub fn inproc(&self) -> &InprocBus {
        &self.inner.inproc
    }

    pub fn shm_domain(&self) -> &str {
        &self.inner.shm_domain
    }

    pub fn clock(&self) -> Arc<dyn Clock> {
        self.inner.clock.clone()
    }

    /// Where this context's nodes report readiness, if anywhere.
    pub fn ready_dir(&self) -> Option<&Path> {
        self.inner.ready_dir.as_deref()
    }

    /// The DDS participant, created on first use.
    pub fn dds(&self) -> Result<&DdsContext, CreateError> {
        self.inner
            .dds
            .get_or_init(|| DdsContext::new(self.inner.dds_config.clone()).map_err(|e| e.to_string()))
            .as_ref()
            .map_err(|e| CreateError::Dds(e.clone()))
    }
}
