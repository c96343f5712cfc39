#!/usr/bin/env bash
# The test command: installs what the tests need, then builds once (release) and runs
# every test. Interop tests talk to real independent peers (Eclipse Cyclone DDS and
# rosbags from PyPI), which this script installs into .venv.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

# One build directory outside the clone, so later runs on this machine build only what
# changed; a fresh machine builds from scratch.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}"

# Python peers (and, as root, the socket-buffer sysctls large DDS samples need).
TJY_PYTHON="$(scripts/setup_peers.sh)"
export TJY_PYTHON

# Shared-memory state of processes killed in an earlier run.
rm -f /dev/shm/tjy_c* /dev/shm/tjy_cli* /dev/shm/tjy_bench* 2>/dev/null || true

# The `ci` profile (Cargo.toml) is release without cross-crate LTO: the tests run at
# release speed, and a run that rebuilds the workspace takes minutes, not half an hour.
cargo fmt --all -- --check
cargo build --profile ci --workspace --all-targets
cargo test --profile ci --workspace
