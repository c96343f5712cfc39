//! Injected clocks: algorithms and nodes ask the clock, never the OS, for the time, so
//! replayed bags and tests control time.

use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::Arc;

/// A source of time in nanoseconds (ROS `builtin_interfaces/Time` epoch).
pub trait Clock: Send + Sync + std::fmt::Debug {
    fn now_ns(&self) -> i64;
}

/// Wall-clock time (`CLOCK_REALTIME`), what ROS 2 uses by default.
#[derive(Debug, Default, Clone, Copy)]
pub struct SystemClock;

impl Clock for SystemClock {
    fn now_ns(&self) -> i64 {
        wall_ns()
    }
}

/// Nanoseconds since the Unix epoch. Transport code uses it for latency stamps; node
/// logic must use its injected [`Clock`] instead.
pub fn wall_ns() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0)
}

/// A clock set by hand (tests) or by `/clock` messages (bag replay).
#[derive(Debug, Default)]
pub struct ManualClock {
    ns: AtomicI64,
}

impl ManualClock {
    pub fn new(start_ns: i64) -> Arc<Self> {
        Arc::new(Self { ns: AtomicI64::new(start_ns) })
    }

    pub fn set_ns(&self, ns: i64) {
        self.ns.store(ns, Ordering::SeqCst);
    }

    pub fn advance_ns(&self, d: i64) {
        self.ns.fetch_add(d, Ordering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> i64 {
        self.ns.load(Ordering::SeqCst)
    }
}
