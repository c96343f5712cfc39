//! Stop tokens: how a node learns it should stop, drain its queues and return. A token
//! is set by its owner (the single-process launcher stops nodes one by one) or follows
//! the process's SIGINT / SIGTERM (a node run as its own process).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

static SIGNALLED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    SIGNALLED.store(true, Ordering::SeqCst);
}

/// Route SIGINT and SIGTERM to the stop flag (idempotent).
pub fn install_signal_handlers() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

/// Whether SIGINT or SIGTERM arrived since [`install_signal_handlers`].
pub fn signalled() -> bool {
    SIGNALLED.load(Ordering::SeqCst)
}

/// Cheap to clone; all clones see the same flag.
#[derive(Debug, Clone, Default)]
pub struct Stop {
    flag: Arc<AtomicBool>,
    follows_signals: bool,
}

impl Stop {
    pub fn new() -> Self {
        Self::default()
    }

    /// A token that is also set by SIGINT / SIGTERM (installs the handlers).
    pub fn from_signals() -> Self {
        install_signal_handlers();
        Self { flag: Arc::default(), follows_signals: true }
    }

    pub fn stop(&self) {
        self.flag.store(true, Ordering::SeqCst);
    }

    pub fn is_stopped(&self) -> bool {
        self.flag.load(Ordering::SeqCst) || (self.follows_signals && signalled())
    }

    /// Sleep up to `d`, waking early on stop; true when stopped.
    pub fn sleep(&self, d: Duration) -> bool {
        let end = Instant::now() + d;
        loop {
            if self.is_stopped() {
                return true;
            }
            let now = Instant::now();
            if now >= end {
                return false;
            }
            std::thread::sleep((end - now).min(Duration::from_millis(10)));
        }
    }
}
