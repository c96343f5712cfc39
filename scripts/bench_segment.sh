#!/usr/bin/env bash
# Inference speed of `tjy segment infer` beside the PyTorch RandLA-Net peer
# (scripts/bench_randla_torch.py), on the same cloud, runs alternating on the shared
# machine: ours with the fused engine (the default), ours with burn's tensor forward pass,
# then the peer over as many crops as our run made. /usr/bin/time -v around each run for
# the wall time and peak RSS. One line per run, then the medians.
#
#   scripts/bench_segment.sh CLOUD.ply [RUNS] [MODEL]     (default 3 runs, models/laser)
#
# TJY_BIN: a tjy binary built from this tree (default: the release build). The peer's
# venv (TJY_TORCH_VENV, default ~/.cache/tjyroad/torch-venv) gets torch, numpy and scipy
# from pip the first time (~6 GB with torch's CUDA libraries, which it does not use here).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
cloud="${1:?usage: scripts/bench_segment.sh CLOUD.ply [RUNS] [MODEL]}"
runs="${2:-3}"
model="${3:-models/laser}"
# TJY_BIN: a tjy binary built from this tree; otherwise the release build.
source scripts/tjy_bin.sh
venv="${TJY_TORCH_VENV:-$HOME/.cache/tjyroad/torch-venv}"
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
"$venv/bin/python" -c "import torch, scipy, numpy" 2>/dev/null ||
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check torch numpy scipy
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

rss() { # /usr/bin/time -v output → peak RSS in MB
    awk '/Maximum resident set size/ {printf "%.0f", $6 / 1024}' "$1"
}
field() { # JSON file, key → value
    python3 -c "import json,sys; print(json.load(open(sys.argv[1]))[sys.argv[2]])" "$1" "$2"
}
results="$tmp/results.tsv"
for r in $(seq 1 "$runs"); do
    for net in fused burn; do
        /usr/bin/time -v "$TJY" segment infer --model "$model" --in "$cloud" --out "$tmp/pred.ply" \
            --points 4096 --network "$net" --json > "$tmp/ours.json" 2> "$tmp/time.txt"
        crops="$(field "$tmp/ours.json" crops)"
        printf '%s\t%s\t%s\t%s\t%s\n' "$r" "ours-$net" "$(field "$tmp/ours.json" seconds)" \
            "$(field "$tmp/ours.json" points_per_s)" "$(rss "$tmp/time.txt")" >> "$results"
    done
    /usr/bin/time -v "$venv/bin/python" scripts/bench_randla_torch.py --in "$cloud" --crops "$crops" \
        --points 4096 --batch 4 --threads 2 > "$tmp/peer.json" 2> "$tmp/time.txt"
    printf '%s\t%s\t%s\t%s\t%s\n' "$r" "pytorch-randla-net" "$(field "$tmp/peer.json" seconds)" \
        "$(field "$tmp/peer.json" points_per_s)" "$(rss "$tmp/time.txt")" >> "$results"
    tail -n 3 "$results"
done
python3 - "$results" <<'EOF'
import statistics, sys
rows = [l.split("\t") for l in open(sys.argv[1]).read().split("\n") if l]
print("median over runs: who, seconds, points/s, peak RSS (MB)")
for who in dict.fromkeys(r[1] for r in rows):
    mine = [r for r in rows if r[1] == who]
    med = lambda i: statistics.median(float(r[i]) for r in mine)
    print(f"{who}\t{med(2):.2f}\t{med(3):.0f}\t{med(4):.0f}")
EOF
