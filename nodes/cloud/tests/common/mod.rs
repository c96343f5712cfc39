//! Test helpers: the shared real data and the peer Python come from `tjy_graph::testing`
//! (a dev-dependency only: the library does not depend on the middleware).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

pub use tjy_graph::testing::data_dir;

/// The workspace's peer Python (`$TJY_PYTHON`, else `.venv`).
pub fn python() -> PathBuf {
    tjy_graph::testing::peer_python()
}

/// Every file under `dir` (recursively) whose extension is one of `exts`, sorted.
pub fn files(dir: &Path, exts: &[&str]) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display())) {
            let p = e.expect("dir entry").path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| exts.iter().any(|e| x.eq_ignore_ascii_case(e))) {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}
