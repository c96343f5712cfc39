//! Finding the shared real data and the peer Python, the way the rest of the workspace's
//! tests do (`tjy_graph::testing`), without depending on the middleware crate.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `$TJY_DATA`, else the first `shared/data` above the workspace.
pub fn data_dir() -> PathBuf {
    if let Ok(p) = std::env::var("TJY_DATA") {
        return PathBuf::from(p);
    }
    let root = workspace_root();
    for up in root.ancestors() {
        let d = up.join("shared/data");
        if d.join("README.md").exists() {
            return d;
        }
    }
    panic!("no shared/data above {}: set TJY_DATA to the data folder", root.display());
}

/// `$TJY_PYTHON`, else the workspace's `.venv` (installed by scripts/setup_peers.sh).
pub fn python() -> PathBuf {
    if let Ok(p) = std::env::var("TJY_PYTHON") {
        return PathBuf::from(p);
    }
    let p = workspace_root().join(".venv/bin/python");
    assert!(p.exists(), "no peer venv at {}: run ./scripts/test.sh (or scripts/setup_peers.sh)", p.display());
    p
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
