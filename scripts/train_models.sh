#!/usr/bin/env bash
# Trains the shipped segmentation models (models/laser, models/image, models/kitti) on
# this machine (2 cores: each training run is sized to finish within ~45 minutes; the
# issue allows 60).
#
#   scripts/train_models.sh [worlds|laser|image|calibrate|kitti|kitti_scratch|eval|all]   (default: all)
#
# Data: test-world scenes of the `small` preset, seeds 11-13 for training, 14 for
# validation (best-epoch selection), 14-16 for calibration; seeds 99 and 98 are the
# held-out test scenes and are never seen in training or calibration. Laser clouds are the drive bags georeferenced by lidar_ingest's core,
# labelled from the per-ray truth (`tjy ingest --drive --truth`); image clouds are the
# photogrammetry-like UAV clouds with their truth labels. kitti fine-tunes the laser
# model on SemanticKITTI 000700 (a new head, every layer trained at lr 0.01, which beat the
# paper's decoder-layer-4-only setting here: BENCHMARKS.md) and is evaluated on 000750.
# kitti_scratch is the comparison for it: the same network trained on 000700 alone from
# random weights with the same budget (15 x 20 steps), evaluated on 000750 beside it
# (out/train/kitti_scratch, not shipped). Both run each batch as one share (--replicas 1),
# one trainer for the pair: on these short runs the two-share trainer gave the opposite
# order (BENCHMARKS.md). `worlds` only generates the scenes. After training, the laser
# and image models are calibrated on the validation worlds 14-16 (`tjy segment
# calibrate`: per-class decision offsets that undo the prior class-balanced training
# leaves; `calibrate` re-runs only that step), with every point taking two centre-weighed
# votes, as `eval` then infers the held-out worlds 99 and 98.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# TJY_BIN: a tjy binary built from this tree; otherwise the release build.
source scripts/tjy_bin.sh
WORK="${TJY_TRAIN_DIR:-out/train}"
DATA="${TJY_DATA:-../shared/data}"
what="${1:-all}"
mkdir -p "$WORK" models

world() { # seed → $WORK/wSEED with laser and image clouds
    local s=$1 d="$WORK/w$1"
    if [ ! -f "$d/laser.ply" ]; then
        "$TJY" world generate --preset small --seed "$s" --out "$d" >/dev/null
        "$TJY" ingest --drive "$d/drive" --truth "$d/truth" --out "$d/laser.ply"
        cp "$d/truth/uav_cloud.ply" "$d/image.ply"
    fi
}
for s in 11 12 13 14 15 16 99 98; do world "$s"; done

kitti_truth() { # SemanticKITTI 000750 with its labels, as PLY, once
    [ -f "$WORK/k750.truth.ply" ] || "$TJY" ingest "$DATA/semantickitti/points/000750.npy" --out "$WORK/k750.truth.ply"
}

ship() { # run dir → models/NAME
    cp "$1/model.json" "models/$2.json"
    cp "$1/model.bpk" "models/$2.bpk"
    cp "$1/metrics.csv" "models/$2.metrics.csv"
}

calibrate() { # models/NAME, fitted on the NAME clouds of worlds 14-16, in place
    "$TJY" segment calibrate --model "models/$1" --val "$WORK"/w1{4,5,6}/"$1.ply" --out "models/$1" \
        --points 4096 --votes 2 --json > "$WORK/$1.calibrate.json"
}

if [ "$what" = laser ] || [ "$what" = all ]; then
    /usr/bin/time -v "$TJY" segment train --variant laser \
        --data "$WORK"/w1{1,2,3}/laser.ply --val "$WORK/w14/laser.ply" --out "$WORK/laser" \
        --points 4096 --batch 4 --epochs 40 --steps 50 --val-crops 16 --val-whole --lr-decay 0.97 \
        --seed 1 2> "$WORK/laser.time"
    ship "$WORK/laser" laser
    calibrate laser
fi
if [ "$what" = image ] || [ "$what" = all ]; then
    /usr/bin/time -v "$TJY" segment train --variant image \
        --data "$WORK"/w1{1,2,3}/image.ply --val "$WORK/w14/image.ply" --out "$WORK/image" \
        --points 4096 --batch 4 --epochs 40 --steps 50 --val-crops 16 --seed 1 2> "$WORK/image.time"
    ship "$WORK/image" image
    calibrate image
fi
if [ "$what" = calibrate ]; then
    calibrate laser
    calibrate image
fi
if [ "$what" = kitti ] || [ "$what" = all ]; then
    "$TJY" segment finetune --model models/laser --classes 7 --all-layers --lr 0.01 \
        --data "$DATA/semantickitti/points/000700.npy" --out "$WORK/kitti" \
        --points 4096 --batch 4 --epochs 15 --steps 20 --seed 1 --replicas 1
    ship "$WORK/kitti" kitti
fi
if [ "$what" = kitti_scratch ] || [ "$what" = all ]; then
    "$TJY" segment train --variant laser \
        --data "$DATA/semantickitti/points/000700.npy" --out "$WORK/kitti_scratch" \
        --points 4096 --batch 4 --epochs 15 --steps 20 --seed 1 --replicas 1
    "$TJY" segment infer --model "$WORK/kitti_scratch/model" --in "$DATA/semantickitti/points/000750.npy" \
        --out "$WORK/k750.scratch.pred.ply" --points 4096
    kitti_truth
    "$TJY" segment eval --pred "$WORK/k750.scratch.pred.ply" --truth "$WORK/k750.truth.ply" --json \
        > models/kitti_scratch.eval_000750.json
    cp "$WORK/kitti_scratch/metrics.csv" models/kitti_scratch.metrics.csv
fi
if [ "$what" = eval ] || [ "$what" = all ]; then
    for m in laser image; do
        # Two centre-weighed votes per point, as the models are calibrated.
        for w in 99 98; do
            "$TJY" segment infer --model "models/$m" --in "$WORK/w$w/$m.ply" --out "$WORK/w${w}_$m.pred.ply" --points 4096 --votes 2
            "$TJY" segment eval --pred "$WORK/w${w}_$m.pred.ply" --truth "$WORK/w$w/$m.ply" --json > "models/$m.eval_w$w.json"
        done
    done
    kitti_truth
    # The fine-tuned model, and its source without fine-tuning, on the unseen scan.
    for m in kitti laser; do
        "$TJY" segment infer --model "models/$m" --in "$DATA/semantickitti/points/000750.npy" --out "$WORK/k750.$m.pred.ply" --points 4096
        "$TJY" segment eval --pred "$WORK/k750.$m.pred.ply" --truth "$WORK/k750.truth.ply" --json > "models/$m.eval_000750.json"
    done
    cat models/*.eval_*.json
fi
