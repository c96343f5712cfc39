//! Readiness: how a launched node tells its launcher that it is set up.
//!
//! A volatile topic delivers only what is published after a subscriber is matched, so a
//! bag player that starts before the graph's subscribers exist (a node still loading its
//! model) or before DDS discovery has matched them (a reader found a few hundred ms after
//! another) loses the first messages for them, silently. `ros2 launch` leaves this to a
//! `--delay`; `tjy launch` instead waits for each node to be ready and then has the player
//! wait until every topic has as many subscribers as the graph has readers for it.
//!
//! A node is ready the first time it waits for a message on any of its subscribers (its
//! set-up, every subscription made, is behind it), or, for a node that subscribes to
//! nothing, the first time it publishes. It then writes its subscribed topics, one per
//! line, to `<dir>/<name>.ready`, where `dir` is the context's ready folder (given to
//! launched processes in `$TJY_READY_DIR`). Without a ready folder nothing is written.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// The environment variable a launcher names its ready folder in.
pub const READY_DIR_ENV: &str = "TJY_READY_DIR";

/// The ready file of the node with fully qualified name `fqn` in `dir`.
pub fn ready_file(dir: &Path, fqn: &str) -> PathBuf {
    let name = fqn.trim_start_matches('/').replace('/', "__");
    dir.join(format!("{name}.ready"))
}

/// The topics a ready node subscribes to, or `None` while it is not ready.
pub fn read_ready(dir: &Path, fqn: &str) -> Option<Vec<String>> {
    let text = std::fs::read_to_string(ready_file(dir, fqn)).ok()?;
    Some(text.lines().map(str::trim).filter(|l| !l.is_empty()).map(String::from).collect())
}

/// One node's readiness: the topics it subscribed to, written once.
#[derive(Debug)]
pub(crate) struct Readiness {
    file: Option<PathBuf>,
    topics: Mutex<Vec<String>>,
    done: AtomicBool,
}

impl Readiness {
    pub(crate) fn new(dir: Option<&Path>, fqn: &str) -> Self {
        Self { file: dir.map(|d| ready_file(d, fqn)), topics: Mutex::new(Vec::new()), done: AtomicBool::new(false) }
    }

    pub(crate) fn subscribed(&self, topic: &str) {
        self.topics.lock().unwrap_or_else(|e| e.into_inner()).push(topic.to_string());
    }

    /// The node waits for a message: it is ready.
    pub(crate) fn receiving(&self) {
        if !self.done.load(Ordering::Relaxed) {
            self.write();
        }
    }

    /// The node publishes: ready if it subscribes to nothing (a pure source).
    pub(crate) fn publishing(&self) {
        if !self.done.load(Ordering::Relaxed) && self.topics.lock().unwrap_or_else(|e| e.into_inner()).is_empty() {
            self.write();
        }
    }

    fn write(&self) {
        if self.done.swap(true, Ordering::SeqCst) {
            return;
        }
        let Some(file) = &self.file else { return };
        let mut text = String::new();
        for t in self.topics.lock().unwrap_or_else(|e| e.into_inner()).iter() {
            text.push_str(t);
            text.push('\n');
        }
        // Written whole, then renamed: a launcher never reads half a list.
        let tmp = file.with_extension("ready.part");
        if let Err(e) = std::fs::write(&tmp, text).and_then(|()| std::fs::rename(&tmp, file)) {
            tracing::warn!(file = %file.display(), "cannot write the ready file: {e}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_node_is_ready_once_it_receives_and_lists_its_subscriptions() {
        let dir = std::env::temp_dir().join(format!("tjy_ready_test_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let r = Readiness::new(Some(&dir), "/ns/seg");
        r.subscribed("/a");
        r.publishing(); // has subscriptions: publishing does not make it ready
        assert_eq!(read_ready(&dir, "/ns/seg"), None);
        r.subscribed("/b");
        r.receiving();
        r.subscribed("/c"); // after the fact: not listed
        r.receiving();
        assert_eq!(read_ready(&dir, "/ns/seg"), Some(vec!["/a".to_string(), "/b".to_string()]));
        let src = Readiness::new(Some(&dir), "/src");
        src.publishing();
        assert_eq!(read_ready(&dir, "/src"), Some(vec![]));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
