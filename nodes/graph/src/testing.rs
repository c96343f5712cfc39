//! Support for tests that talk to the independent Python peers (Cyclone DDS, rosbags,
//! mcap), which `scripts/setup_peers.sh` installs into the workspace's `.venv`.

use std::path::PathBuf;

/// The workspace root (where `.venv` and `scripts/` live): the nearest folder above the
/// package under test whose `Cargo.toml` has a `[workspace]` table.
///
/// Read from `CARGO_MANIFEST_DIR` at run time (cargo sets it for every test binary), not
/// at compile time: two clones sharing one `CARGO_TARGET_DIR` reuse each other's
/// compiled crates, and a path baked in by `env!` would point into the other clone.
pub fn workspace_root() -> PathBuf {
    let start = manifest_dir();
    start
        .ancestors()
        .find(|d| std::fs::read_to_string(d.join("Cargo.toml")).is_ok_and(|t| t.contains("[workspace]")))
        .map_or_else(|| start.join("../.."), PathBuf::from)
}

/// The package under test's folder: `$CARGO_MANIFEST_DIR` at run time, else where this
/// crate was compiled.
pub fn manifest_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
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

/// The Ouster SDK's Python (`$TJY_OUSTER_PYTHON`, else `.venv-ouster`, which
/// `scripts/setup_peers.sh` makes: the SDK pins another rosbags than the CDR tests).
pub fn ouster_python() -> PathBuf {
    if let Ok(p) = std::env::var("TJY_OUSTER_PYTHON") {
        return PathBuf::from(p);
    }
    let p = workspace_root().join(".venv-ouster/bin/python");
    assert!(p.exists(), "no Ouster SDK venv at {}: run ./scripts/test.sh (or scripts/setup_peers.sh)", p.display());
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
