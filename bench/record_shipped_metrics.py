"""Writes service/assets/model_metrics.json for the shipped model (see reproduce_shipped_model.sh).

    .venv/bin/python bench/record_shipped_metrics.py --model service/assets/model.onnx \
        --run runs/tiny --eval source=data/source_val --eval target=data/target_val

Evaluates the ONNX model on each ``--eval NAME=DIR`` set, renders the small ``check`` set that
``tests/trainer/test_shipped_model.py`` re-renders, records its metrics with tolerances, and
stores the command that reproduces the model.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import onnx

from selfsup3d.cli import main as selfsup3d
from trainer.data import KittiObjectDataset
from trainer.engine import evaluate
from trainer.predictor import load_predictor

CHECK = {"domain": "source", "frames": 24, "seed": 9001}
TOLERANCE = {"ap": 0.08, "abs_rel": 0.03, "med_err_deg": 4.0}


def _summary(result) -> dict:
    d, v = result.operating.depth, result.operating.viewpoint
    return {
        "frames": result.operating.n_frames,
        "ap": result.ap,
        "recall": result.operating.recall,
        "precision": result.operating.precision,
        "delta_1.25": d["delta_1.25"],
        "abs_rel": d["abs_rel"],
        "sq_rel": d["sq_rel"],
        "rmse": d["rmse"],
        "rmse_log": d["rmse_log"],
        "acc_pi_4": v["acc_pi_4"],
        "acc_pi_6": v["acc_pi_6"],
        "med_err_deg": v["med_err_deg"],
    }


def train_summary(runs: list[str]) -> dict:
    """Epochs, images, time and speed of each training stage (from metrics.jsonl)."""
    stages = []
    for run in runs:
        log = [json.loads(x) for x in (Path(run) / "metrics.jsonl").read_text().splitlines()]
        images, seconds = sum(r["images"] for r in log), sum(r["seconds"] for r in log)
        stages.append(
            {
                "run": str(run),
                "epochs": len(log),
                "images": images,
                "seconds": seconds,
                "images_per_s": images / seconds,
                "final_loss": log[-1]["loss"],
            }
        )
    total_images = sum(s["images"] for s in stages)
    total_seconds = sum(s["seconds"] for s in stages)
    return {
        "stages": stages,
        "images": total_images,
        "seconds": total_seconds,
        "images_per_s": total_images / total_seconds,
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--model", default="service/assets/model.onnx")
    p.add_argument("--run", action="append", required=True, help="training run(s), in order")
    p.add_argument("--eval", action="append", default=[], help="NAME=DIR")
    p.add_argument("--out", default="service/assets/model_metrics.json")
    p.add_argument("--command", default="bench/reproduce_shipped_model.sh")
    args = p.parse_args()
    predict, spec, _ = load_predictor(args.model, threads=2)
    meta = {x.key: x.value for x in onnx.load(args.model).metadata_props}
    record: dict = {
        "command": args.command,
        "model": Path(args.model).name,
        "input_size": [spec.input_width, spec.input_height],
        "config_sha256": meta["config_sha256"],
        "data_manifest_sha256": meta["data_manifest_sha256"],
        "score_threshold": 0.5,
        "eval": {},
    }
    record["train"] = train_summary(args.run)
    for item in args.eval:
        name, directory = item.split("=", 1)
        result = evaluate(predict, KittiObjectDataset(directory, spec, train=False), spec)
        record["eval"][name] = {"data": directory, **_summary(result)}
    with tempfile.TemporaryDirectory() as tmp:
        argv = ["synth", "dataset", "--domain", CHECK["domain"], "--frames", str(CHECK["frames"])]
        argv += ["--seed", str(CHECK["seed"]), "--out", tmp, "--workers", "2", "--no-progress"]
        assert selfsup3d(argv) == 0
        result = evaluate(predict, KittiObjectDataset(tmp, spec, train=False), spec)
        summary = _summary(result)
    record["check"] = {
        **CHECK,
        "metrics": {k: summary[k] for k in TOLERANCE},
        "tolerance": TOLERANCE,
    }
    text = json.dumps(record, indent=2, default=lambda x: None if math.isnan(x) else x)
    Path(args.out).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
