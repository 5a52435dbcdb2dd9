"""``selfsup3d export``: a trained run → ONNX (optionally INT8-quantised).

    selfsup3d export --run runs/tiny --out model.onnx [--int8 --calib DIR]

``--int8`` writes static INT8 (onnxruntime QDQ) calibrated on ``--calib-images`` images of the
run's training data (or ``--calib``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from trainer.checkpoint import load_model
from trainer.data import DatasetError, KittiObjectDataset
from trainer.export import export, quantize_int8

__all__ = ["calibration_batches", "main"]


def calibration_batches(roots: list[str], spec, count: int, seed: int = 0):
    """Yields up to ``count`` preprocessed (1, 3, H, W) images drawn evenly from ``roots``."""
    datasets = [KittiObjectDataset(r, spec, train=False) for r in roots]
    rng = np.random.default_rng(seed)
    per = max(1, count // len(datasets))
    for ds in datasets:
        for index in rng.permutation(len(ds))[:per]:
            yield ds[int(index)]["image"].numpy()[None]


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="selfsup3d export", description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="run directory or checkpoint")
    p.add_argument("--out", required=True, help="output .onnx")
    p.add_argument("--int8", action="store_true", help="static INT8 quantisation (QDQ)")
    p.add_argument("--calib", help="calibration data dir(s) (default: the run's training data)")
    p.add_argument("--calib-images", type=int, default=200)
    args = p.parse_args(argv)
    try:
        model, config, state = load_model(args.run)
        out = Path(args.out)
        fingerprint = state.get("data_fingerprint", "")
        if not args.int8:
            export(model, config, out, data_manifest_sha256=fingerprint)
        else:
            roots = args.calib.split(",") if args.calib else list(state.get("data", []))
            if not roots:
                raise ValueError("--int8: no calibration data (pass --calib DIR)")
            fp32 = out.with_suffix(".fp32.onnx")
            export(model, config, fp32, data_manifest_sha256=fingerprint)
            quantize_int8(fp32, out, calibration_batches(roots, model.spec, args.calib_images))
            fp32.unlink()
    except (DatasetError, ValueError, FileNotFoundError) as exc:
        print(f"selfsup3d export: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}", file=sys.stderr)
    return 0
