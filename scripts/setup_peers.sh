#!/usr/bin/env bash
# Creates the Python venv that holds the independent interop peers (Cyclone DDS, rosbags,
# mcap, laspy + lazrs for the LAS/LAZ reader tests, trimesh for the OBJ tests; and the npm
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

# The Khronos glTF validator (npm), for the reconstructor's scene.glb test; the stamp
# keys on the pinned version.
node_peers="$repo_root/.node_peers"
gltf_validator="gltf-validator@2.0.0-dev.3.10"
if [[ ! -f "$node_peers/.stamp" || "$(cat "$node_peers/.stamp")" != "$gltf_validator" ]]; then
  mkdir -p "$node_peers"
  npm install --silent --no-audit --no-fund --prefix "$node_peers" "$gltf_validator" >&2
  printf '%s\n' "$gltf_validator" >"$node_peers/.stamp"
fi

echo "$venv/bin/python"
