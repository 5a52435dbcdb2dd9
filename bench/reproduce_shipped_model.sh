#!/usr/bin/env bash
# Reproduces service/assets/model.onnx and model_metrics.json (the shipped default model).
#
# What was actually run for the committed model (on the shared 2-core machine, under load):
# frames 0..2316 of the source domain (seed 0; two of them were missing from the set used,
# an interrupted render), `tiny` for 4 epochs (Adam 1e-3, cosine, batch 16), then 2 more epochs
# from those weights at lr 5e-4 (seed 1), export, and metrics on 300 held-out source frames
# (seed 101) and 300 target frames (seed 102).
set -euo pipefail
cd "$(dirname "$0")/.."
D=${DATA:-data/shipped}
RUN=${RUN:-runs/shipped_tiny}
PY=${PY:-.venv/bin/python}
S3D=${S3D:-.venv/bin/selfsup3d}
$S3D synth dataset --domain source --frames 2317 --seed 0 --out "$D/source_train" --workers 2
$S3D synth dataset --domain source --frames 300 --seed 101 --out "$D/source_val" --workers 2
$S3D synth dataset --domain target --frames 300 --seed 102 --out "$D/target_val" --workers 2
$S3D train --data "$D/source_train" --config tiny --out "$RUN/stage1" --epochs 4 --seed 0
$S3D train --data "$D/source_train" --init "$RUN/stage1" --out "$RUN/stage2" --epochs 2 \
    --lr 5e-4 --seed 1
$S3D export --run "$RUN/stage2" --out service/assets/model.onnx
$PY bench/record_shipped_metrics.py --model service/assets/model.onnx --run "$RUN/stage1" \
    --run "$RUN/stage2" \
    --eval "source=$D/source_val" --eval "target=$D/target_val"
