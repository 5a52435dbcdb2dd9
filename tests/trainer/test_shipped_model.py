"""The shipped default model (service/assets/model.onnx) against its recorded metrics.

Renders a fresh small set of the synthetic world (the domain, seed and size recorded in
``model_metrics.json`` under ``check``), runs the ONNX model through onnxruntime and the numpy
decoder the service uses, and compares AP, AbsRel and MedErr with the recorded values within
the recorded tolerances.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mapping.contracts.model_spec import ModelSpec
from selfsup3d.cli import main as selfsup3d
from trainer.data import KittiObjectDataset
from trainer.engine import evaluate
from trainer.predictor import load_predictor

ASSETS = Path(__file__).resolve().parents[2] / "service" / "assets"
MODEL, METRICS = ASSETS / "model.onnx", ASSETS / "model_metrics.json"

pytestmark = pytest.mark.skipif(not MODEL.is_file(), reason="no shipped model yet")


def test_metrics_file_describes_the_model():
    import onnx

    record = json.loads(METRICS.read_text())
    assert {"command", "train", "eval", "check"} <= set(record)
    meta = {p.key: p.value for p in onnx.load(str(MODEL)).metadata_props}
    spec = ModelSpec.from_metadata(meta)
    assert meta["config_sha256"] == record["config_sha256"]
    assert (spec.input_width, spec.input_height) == tuple(record["input_size"])
    assert MODEL.stat().st_size < 8 * 2**20


def test_shipped_model_reproduces_its_metrics(tmp_path):
    check = json.loads(METRICS.read_text())["check"]
    data = tmp_path / "fresh"
    argv = ["synth", "dataset", "--domain", check["domain"], "--frames", str(check["frames"])]
    argv += ["--seed", str(check["seed"]), "--out", str(data), "--workers", "2", "--no-progress"]
    assert selfsup3d(argv) == 0
    predict, spec, _ = load_predictor(str(MODEL), threads=2)
    result = evaluate(predict, KittiObjectDataset(data, spec, train=False), spec)
    got = {
        "ap": result.ap,
        "abs_rel": result.operating.depth["abs_rel"],
        "med_err_deg": result.operating.viewpoint["med_err_deg"],
    }
    want, tol = check["metrics"], check["tolerance"]
    assert got["ap"] >= want["ap"] - tol["ap"], got
    assert got["abs_rel"] <= want["abs_rel"] + tol["abs_rel"], got
    assert got["med_err_deg"] <= want["med_err_deg"] + tol["med_err_deg"], got
