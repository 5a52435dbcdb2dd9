"""Training and export as library calls: ``trainer.fit.fit`` / ``export`` (no argv anywhere)."""

from __future__ import annotations

import dataclasses

import numpy as np
import onnxruntime as ort
import torch

from selfsup3d.cli import main as selfsup3d
from trainer.checkpoint import load_checkpoint
from trainer.config import get_config
from trainer.fit import Run, Source, export, fit


def _tiny(seed: int = 3):
    """The tiny preset at 256×96 (depths normalised to its focal length at that scale)."""
    config = get_config("tiny")
    m = config.model
    config.model = dataclasses.replace(
        m, input_width=256, input_height=96, focal_ref=m.focal_ref * 0.4
    )
    config.seed, config.threads = seed, 1
    config.optim = dataclasses.replace(config.optim, epochs=2, batch_size=8)
    config.data = dataclasses.replace(config.data, num_workers=0)
    return config


def test_fit_and_export_as_library_calls(fixture_dataset, tmp_path):
    config = _tiny()
    run = fit(config, [fixture_dataset], tmp_path / "run", epoch_size=16, progress=False)
    assert isinstance(run, Run) and run.checkpoint.is_file()
    assert [r["epoch"] for r in run.metrics()] == [0, 1]
    assert all(np.isfinite(r["loss"]) for r in run.metrics())
    assert run.config.model.anchors != config.model.anchors  # k-means over the data
    assert config.model.anchors == get_config("tiny").model.anchors  # the argument is untouched
    path = export(run, tmp_path / "m.onnx")
    session = ort.InferenceSession(str(path))
    out = session.run(None, {"image": np.zeros((2, 3, 96, 256), np.float32)})[0]
    assert out.shape[0] == 2
    # Fine-tuning from the first run: more sources, weighted, with incomplete labels, or
    # complete only on some frames (reviewed ones).
    mix = [Source(fixture_dataset), Source(fixture_dataset, 0.5, complete=False)]
    mix.append(Source(fixture_dataset, 0.5, complete=frozenset({"000003", "000001"})))
    tuned = fit(config, mix, tmp_path / "ft", init=run.dir, epoch_size=8, progress=False)
    state = load_checkpoint(tuned.dir)
    assert state["data_weights"] == [1.0, 0.5, 0.5]
    assert state["data_complete"] == [True, False, ["000001", "000003"]]
    assert tuned.config.model.anchors == run.config.model.anchors


def test_the_cli_gives_what_fit_gives(fixture_dataset, tmp_path):
    """`selfsup3d train` only turns its flags into fit's config: the same seed, same weights."""
    run = fit(_tiny(), [fixture_dataset], tmp_path / "lib", epoch_size=16, progress=False)
    argv = ["train", "--data", str(fixture_dataset), "--out", str(tmp_path / "cli")]
    argv += ["--epochs", "2", "--epoch-size", "16", "--batch-size", "8", "--workers", "0"]
    argv += ["--threads", "1", "--seed", "3", "--input-size", "256x96", "--no-progress"]
    assert selfsup3d(argv) == 0
    a, b = load_checkpoint(run.dir)["model"], load_checkpoint(tmp_path / "cli")["model"]
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_a_log_gets_one_line_per_epoch_and_no_progress_bars(fixture_dataset, tmp_path, capfd):
    """stderr captured (no terminal): no tqdm bar even with progress on, one line per epoch."""
    fit(_tiny(), [fixture_dataset], tmp_path / "run", epoch_size=16, progress=True)
    err = capfd.readouterr().err
    assert "\r" not in err and "it/s" not in err
    lines = err.strip().splitlines()
    assert [line.split(":")[0] for line in lines] == ["train", "epoch 0", "epoch 1"]
