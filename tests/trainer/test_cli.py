"""selfsup3d train / eval / export end to end on a tiny drawn dataset."""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnxruntime as ort
import pytest
import torch

from selfsup3d.cli import main as selfsup3d
from trainer.checkpoint import load_checkpoint
from trainer.config import get_config


def _train(fixture, out, *extra):
    argv = ["train", "--data", str(fixture), "--out", str(out), "--epochs", "2"]
    argv += ["--epoch-size", "16", "--batch-size", "8", "--workers", "0", "--no-progress"]
    argv += ["--threads", "1", *extra]
    return selfsup3d(argv)


@pytest.fixture(scope="module")
def small_run(fixture_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert _train(fixture_dataset, out) == 0
    return out


def test_train_writes_checkpoint_log_and_config(small_run):
    lines = [json.loads(x) for x in (small_run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [0, 1]
    assert all(np.isfinite(r["loss"]) for r in lines)
    assert {"loss_depth", "loss_viewpoint", "images_per_s", "train_gflop_per_s"} <= set(lines[0])
    state = load_checkpoint(small_run)
    assert state["epoch"] == 1 and state["data_fingerprint"]
    saved = json.loads((small_run / "config.json").read_text())
    assert saved["model"]["anchors"] == list(state["config"].model.anchors)
    # k-means over the data replaced the preset's evenly spaced anchors
    assert saved["model"]["anchors"] != list(get_config("tiny").model.anchors)


def test_resume_equals_uninterrupted(fixture_dataset, small_run, tmp_path):
    out = tmp_path / "resumed"
    argv = ["--data", str(fixture_dataset), "--out", str(out), "--epoch-size", "16"]
    argv += ["--batch-size", "8", "--workers", "0", "--no-progress", "--threads", "1"]
    assert selfsup3d(["train", *argv, "--epochs", "1"]) == 0
    assert selfsup3d(["train", *argv, "--epochs", "2", "--resume"]) == 0
    a, b = load_checkpoint(small_run)["model"], load_checkpoint(out)["model"]
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6, msg=key)


def test_resume_refuses_changed_data(fixture_dataset, tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(fixture_dataset, data)
    out = tmp_path / "run"
    assert _train(data, out, "--epochs", "1") == 0
    label = sorted((data / "label_2").iterdir())[0]
    label.write_text(label.read_text() + label.read_text().splitlines()[0] + "\n")
    assert _train(data, out, "--resume") == 2
    assert "resume: the training folders (--data) differ" in capsys.readouterr().err
    assert load_checkpoint(out)["epoch"] == 0  # the old run is left as it was


def test_export_and_eval_torch_and_onnx_agree(small_run, fixture_dataset, tmp_path, capsys):
    onnx_path = tmp_path / "m.onnx"
    assert selfsup3d(["export", "--run", str(small_run), "--out", str(onnx_path)]) == 0
    meta = ort.InferenceSession(str(onnx_path)).get_modelmeta().custom_metadata_map
    assert meta["data_manifest_sha256"] == load_checkpoint(small_run)["data_fingerprint"]
    reports = {}
    for name, model in (("torch", small_run), ("onnx", onnx_path)):
        out = tmp_path / f"eval_{name}"
        argv = ["eval", "--model", str(model), "--data", str(fixture_dataset), "--out", str(out)]
        assert selfsup3d([*argv, "--score-threshold", "0.1", "--threads", "1"]) == 0
        reports[name] = json.loads((out / "eval.json").read_text())
        assert (out / "eval.md").read_text().startswith("###")
        assert (out / "error_vs_depth.png").stat().st_size > 1000
    assert reports["torch"]["operating"]["n_gt"] == reports["onnx"]["operating"]["n_gt"] > 0
    assert reports["torch"]["operating"]["tp"] == reports["onnx"]["operating"]["tp"]
    assert "AbsRel" in capsys.readouterr().out


def test_bad_input_exits_2(tmp_path, capsys):
    assert selfsup3d(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "image_2" in capsys.readouterr().err
    assert selfsup3d(["eval", "--model", str(tmp_path / "nope.onnx"), "--data", "x"]) == 2
    assert "nope.onnx" in capsys.readouterr().err
    assert selfsup3d(["export", "--run", str(tmp_path), "--out", str(tmp_path / "m.onnx")]) == 2
    bad = ["train", "--data", f"{tmp_path},{tmp_path}", "--complete", "1", "--out", "r"]
    assert selfsup3d(bad) == 2
    assert "--complete" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("name", "content", "why"),
    [
        ("garbage.onnx", b"garbage\n", "not a loadable ONNX model"),
        ("garbage.pt", b"garbage\n", "not a selfsup3d checkpoint"),
        ("random.pt", bytes(np.random.default_rng(0).integers(0, 256, 512, dtype=np.uint8)), "not a selfsup3d checkpoint"),
        ("empty.pt", b"", "not a selfsup3d checkpoint"),
    ],
)  # fmt: skip
def test_a_file_that_is_no_model_exits_2_with_one_line(
    fixture_dataset, tmp_path, capsys, name, content, why
):
    model = tmp_path / name
    model.write_bytes(content)
    argv = ["eval", "--model", str(model), "--data", str(fixture_dataset)]
    assert selfsup3d(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(model) in err[0] and why in err[0], err
    assert selfsup3d(["export", "--run", str(model), "--out", str(tmp_path / "m.onnx")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_a_torch_file_that_is_no_checkpoint_exits_2(fixture_dataset, tmp_path, capsys):
    model = tmp_path / "weights.pt"
    torch.save({"weights": torch.zeros(2)}, model)
    assert selfsup3d(["eval", "--model", str(model), "--data", str(fixture_dataset)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a selfsup3d checkpoint" in err[0]
