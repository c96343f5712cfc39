#!/usr/bin/env bash
# Creates the Python venv that holds the independent interop peers (Cyclone DDS, rosbags,
# mcap, laspy + lazrs for the LAS/LAZ reader tests, trimesh for the OBJ tests; the Ouster
# SDK in a venv of its own, .venv-ouster; and the npm
# Khronos glTF validator) used by the DDS / CDR / MCAP interop tests. Idempotent: a stamp file keyed on the
# requirement list lets repeat runs skip pip entirely.
set -euo pipefail

repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$repo_root/.venv"

# Exact pins where the peers' APIs matter (rosbags' fielddefs layout, Cyclone's IDL/QoS
# API); ranges elsewhere.
requirements=(
  "cyclonedds==11.0.1"
  "rosbags==0.11.9"
  "mcap>=1.2,<2"
  "mcap-ros2-support>=0.5,<1"
  "numpy>=1.26,<3"
  "laspy>=2.5,<3"
  "lazrs>=0.6,<1"
  "trimesh>=4,<5"
)

# Large DDS samples need socket buffers above the kernel's default cap (see STACK_NOTES).
# Best effort: containers often forbid it.
if [[ "$(id -u)" == "0" ]] && command -v sysctl >/dev/null 2>&1; then
  sysctl -q -w net.core.rmem_max=67108864 net.core.wmem_max=67108864 >/dev/null 2>&1 || true
fi

if [[ ! -x "$venv/bin/python" ]]; then
  python3 -m venv "$venv"
fi

stamp="$venv/.peers-stamp"
want="$(printf '%s\n' "${requirements[@]}" | sha256sum | cut -d' ' -f1)"
if [[ ! -f "$stamp" || "$(cat "$stamp")" != "$want" ]]; then
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "${requirements[@]}"
  printf '%s\n' "$want" >"$stamp"
fi

# The Ouster SDK, the peer of the Ouster capture decoder (nodes/cloud/tests/ouster_peer.rs),
# in a venv of its own: it pins rosbags 0.9.23, the CDR tests pin 0.11.9.
ouster_venv="$repo_root/.venv-ouster"
ouster_requirements=("ouster-sdk==1.0.1")
if [[ ! -x "$ouster_venv/bin/python" ]]; then
  python3 -m venv "$ouster_venv"
fi
ouster_want="$(printf '%s\n' "${ouster_requirements[@]}" | sha256sum | cut -d' ' -f1)"
if [[ ! -f "$ouster_venv/.peers-stamp" || "$(cat "$ouster_venv/.peers-stamp")" != "$ouster_want" ]]; then
  "$ouster_venv/bin/python" -m pip install --quiet --disable-pip-version-check "${ouster_requirements[@]}" >&2
  printf '%s\n' "$ouster_want" >"$ouster_venv/.peers-stamp"
fi

# The Khronos glTF validator (npm), for the reconstructor's scene.glb test; the stamp
# keys on the pinned version.
node_peers="$repo_root/.node_peers"
gltf_validator="gltf-validator@2.0.0-dev.3.10"
if [[ ! -f "$node_peers/.stamp" || "$(cat "$node_peers/.stamp")" != "$gltf_validator" ]]; then
  mkdir -p "$node_peers"
  npm install --silent --no-audit --no-fund --prefix "$node_peers" "$gltf_validator" >&2
  printf '%s\n' "$gltf_validator" >"$node_peers/.stamp"
fi

# Debian packages, only when missing (apt's output goes to stderr: stdout carries the
# Python path): headless Chromium for the screenshot test of `tjy report`'s page
# (tjy/tests/cli_report.rs); iproute2 (`ip netns`, veth) for the two-host graph test
# (tjy/tests/graph_demo.rs).
apt_missing=()
[[ -x /usr/bin/chromium ]] || apt_missing+=(chromium)
command -v ip >/dev/null 2>&1 || apt_missing+=(iproute2)
if (( ${#apt_missing[@]} )); then
  if [[ "$(id -u)" == "0" ]]; then
    { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "${apt_missing[@]}"; } >&2
  else
    echo "setup_peers.sh: missing ${apt_missing[*]}; install as root: apt-get install -y --no-install-recommends ${apt_missing[*]}" >&2
  fi
fi

echo "$venv/bin/python"
