#!/usr/bin/env bash
# Reproduces service/assets/model.onnx and model_metrics.json (the shipped default model):
# render the synthetic source training set and held-out source/target sets, train `tiny`,
# export to ONNX, and record its metrics. About 25 minutes on a 2-core machine.
set -euo pipefail
cd "$(dirname "$0")/.."
D=${DATA:-data/shipped}
RUN=${RUN:-runs/shipped_tiny}
PY=${PY:-.venv/bin/python}
S3D=${S3D:-.venv/bin/selfsup3d}
$S3D synth dataset --domain source --frames 4000 --seed 0 --out "$D/source_train" --workers 2
$S3D synth dataset --domain source --frames 300 --seed 101 --out "$D/source_val" --workers 2
$S3D synth dataset --domain target --frames 300 --seed 102 --out "$D/target_val" --workers 2
$S3D train --data "$D/source_train" --config tiny --out "$RUN" --seed 0
$S3D export --run "$RUN" --out service/assets/model.onnx
$PY bench/record_shipped_metrics.py --model service/assets/model.onnx --run "$RUN" \
    --eval "source=$D/source_val" --eval "target=$D/target_val"
