#!/usr/bin/env bash
# Reproduces the shipped default model: service/assets/model.onnx (the service's default),
# trainer/assets/baseline_tiny.pt (the same weights, the experiment's baseline) and
# service/assets/model_metrics.json (its metrics, re-checked by tests/trainer/test_shipped_model.py).
#
# What was run for the committed model (2-core CPU, 12.8 min of training at 32–43 img/s, a
# busy stretch of the machine; 45–48 img/s when quiet): 5,000 source-domain images rendered at
# 636×192 (KITTI's camera scaled by 0.512, i.e. the network's 640×192 input), `tiny` for
# 6 epochs (Adam 1e-3, cosine, batch 16, seed 0), export, metrics on 300 held-out source frames
# (seed 101) and 300 target frames (seed 102).
set -euo pipefail
cd "$(dirname "$0")/.."
D=${DATA:-data/shipped}
RUN=${RUN:-runs/shipped_tiny}
PY=${PY:-.venv/bin/python}
S3D=${S3D:-.venv/bin/selfsup3d}
$S3D synth dataset --domain source --frames 5000 --seed 0 --width 636 --height 192 \
    --out "$D/source_train" --workers 2
$S3D synth dataset --domain source --frames 300 --seed 101 --out "$D/source_val" --workers 2
$S3D synth dataset --domain target --frames 300 --seed 102 --out "$D/target_val" --workers 2
$S3D train --data "$D/source_train" --config tiny --out "$RUN" --epochs 6 --seed 0
$S3D export --run "$RUN" --out service/assets/model.onnx
$PY - "$RUN" <<'PY'
import sys, torch
s = torch.load(f"{sys.argv[1]}/checkpoint.pt", map_location="cpu", weights_only=False)
keep = {k: s[k] for k in ("format", "config", "model", "epoch", "data_fingerprint")}
torch.save({**keep, "data": s["data"], "data_weights": s["data_weights"]},
           "trainer/assets/baseline_tiny.pt")
PY
$PY bench/record_shipped_metrics.py --model service/assets/model.onnx --run "$RUN" \
    --eval "source=$D/source_val" --eval "target=$D/target_val"
