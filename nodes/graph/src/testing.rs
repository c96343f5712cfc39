//! Support for tests that talk to the independent Python peers (Cyclone DDS, rosbags,
//! mcap), which `scripts/setup_peers.sh` installs into the workspace's `.venv`.

use std::path::PathBuf;

/// The workspace root (where `.venv` and `scripts/` live).
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The peers' Python: `$TJY_PYTHON`, else `.venv/bin/python`. Panics with the command
/// that installs it when neither exists (tests must not silently skip their peer).
pub fn peer_python() -> PathBuf {
    if let Ok(p) = std::env::var("TJY_PYTHON") {
        return PathBuf::from(p);
    }
    let p = workspace_root().join(".venv/bin/python");
    assert!(p.exists(), "no peer venv at {}: run ./scripts/test.sh (or scripts/setup_peers.sh)", p.display());
    p
}

/// The shared real data (`../shared/data` beside the checkout), or `$TJY_DATA`.
/// Looks upward from the workspace, so a clone one level deeper still finds it.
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
