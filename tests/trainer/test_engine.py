"""trainer.engine: schedule, non-finite loss handling, evaluation of a perfect predictor."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mapping.contracts.decoding import Letterbox
from trainer.coder import encode, labels_to_objects, targets_to_raw
from trainer.data import KittiObjectDataset
from trainer.engine import NonFiniteLossError, evaluate, lr_lambda, train_one_epoch

from .conftest import small_config


def test_lr_schedule_warmup_then_cosine():
    f = lr_lambda(total_steps=110, warmup_steps=10, schedule="cosine", final_frac=0.1)
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(10) == pytest.approx(1.0) and f(60) == pytest.approx(0.55)
    assert f(110) == pytest.approx(0.1) and f(500) == pytest.approx(0.1)
    assert lr_lambda(100, 0, "constant", 0.1)(70) == 1.0
    with pytest.raises(ValueError, match="schedule"):
        lr_lambda(10, 0, "linear", 0.0)


class _NanModel(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(()))

    def forward(self, images, targets):
        return {"loss_depth": self.w * math.nan, "loss": self.w * math.nan}


def test_non_finite_loss_stops_with_the_dict():
    model = _NanModel()
    loader = [{"image": torch.zeros(1, 3, 4, 4), "targets": {}}]
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    with pytest.raises(NonFiniteLossError, match="loss_depth"):
        train_one_epoch(model, loader, opt, None, 0, channels_last=False, progress=False)
    assert model.w.item() == 1.0  # no step was taken


def test_evaluate_perfect_predictor_scores_perfectly(fixture_dataset):
    """Feeding the encoded ground truth as 'raw' output gives AP 1 and zero errors."""
    spec = small_config(anchors=(4.0, 8.0, 16.0, 32.0, 64.0)).model.spec()
    ds = KittiObjectDataset(fixture_dataset, spec, train=False)
    ds.frames = ds.frames[:8]
    raws = []
    for frame in ds.frames:
        box = Letterbox.fit(frame.camera.width, frame.camera.height, spec)
        affine = np.array([[box.scale, 0, box.pad_x], [0, box.scale, box.pad_y], [0, 0, 1.0]])
        raws.append(targets_to_raw(encode(labels_to_objects(list(frame.labels), frame.camera,
                                                            affine, spec), spec), spec).numpy())  # fmt: skip
    calls = iter(range(len(raws)))

    def predict(images):
        return np.stack([raws[next(calls)] for _ in range(len(images))])

    result = evaluate(predict, ds, spec, batch_size=3)
    assert result.ap == pytest.approx(1.0)
    assert result.operating.recall == pytest.approx(1.0)
    assert result.operating.depth["abs_rel"] < 1e-4
    assert result.operating.viewpoint["med_err_deg"] < 1e-3
    assert result.as_dict()["ap"] == result.ap and "AbsRel" in result.markdown("t")
