"""trainer.model / trainer.losses: shapes, loss terms, learning on a fixed batch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mapping.contracts.decoding import Letterbox, decode
from mapping.contracts.detections import UNKNOWN_ALPHA
from trainer.coder import encode, labels_to_objects
from trainer.config import get_config
from trainer.data import collate
from trainer.model import build_model, count_parameters

from .conftest import random_cars, small_config


def test_tiny_preset_size_and_shape():
    config = get_config("tiny")
    model = build_model(config.model)
    assert 0.4e6 < count_parameters(model) < 1.0e6
    out = model(torch.rand(2, 3, 192, 640))
    assert out.shape == (
        2,
        12,
        40,
        config.model.spec().num_anchors,
        config.model.spec().num_channels,
    )


def test_paper_preset_input_is_padded_to_multiple_of_32():
    config = get_config("paper")
    assert (config.model.input_width, config.model.input_height) == (1216, 512)
    assert config.optim.lr == 1e-4 and config.optim.batch_size == 8
    assert len(config.model.anchors) == 12 and config.model.backbone == "darknet19"


def _batch(config, n_images=2, seed=0):
    from mapping.geometry.camera import Camera

    spec = config.model.spec()
    camera = Camera.from_K([300.0, 0, 200, 0, 300.0, 75, 0, 0, 1], 400, 150)
    box = Letterbox.fit(400, 150, spec)
    affine = np.array([[box.scale, 0, box.pad_x], [0, box.scale, box.pad_y], [0, 0, 1.0]])
    rng = np.random.default_rng(seed)
    samples = []
    for _ in range(n_images):
        cars = random_cars(rng, camera, 3)
        objects = labels_to_objects(cars, camera, affine, spec)
        targets = encode(objects, spec)
        image = torch.from_numpy(rng.uniform(size=(3, spec.input_height, spec.input_width)))
        samples.append({"image": image.float(), "targets": targets, "gt_boxes": objects["box"]})
    return collate(samples), camera, box


def _seeded_model_and_batch(**model_fields):
    """A freshly initialised (seed 0) small model and a two-image batch for it."""
    config = small_config(**model_fields)
    torch.manual_seed(0)
    model = build_model(config.model, config.loss)
    batch, _, _ = _batch(config)
    return model, batch


@pytest.mark.parametrize("viewpoint", ["multibin", "sincos"])
def test_losses_are_finite_and_have_gradients(viewpoint):
    model, batch = _seeded_model_and_batch(viewpoint=viewpoint)
    losses = model(batch["image"], batch["targets"])
    expected = {"loss", "loss_obj", "loss_noobj", "loss_center", "loss_box", "loss_depth"}
    expected |= {"loss_dims", "loss_viewpoint"}
    assert set(losses) == expected
    assert all(torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    assert all(p.grad is not None for p in model.head.parameters())


def test_no_positives_still_trains_objectness():
    config = small_config()
    model = build_model(config.model, config.loss)
    batch, _, _ = _batch(config)
    batch["targets"]["pos"][:] = False
    batch["targets"]["gt_valid"][:] = False
    losses = model(batch["image"], batch["targets"])
    assert losses["loss_box"].item() == 0.0 and losses["loss_noobj"].item() > 0
    losses["loss"].backward()


@pytest.mark.parametrize("viewpoint", ["multibin", "sincos"])
def test_unknown_headings_have_no_viewpoint_loss(viewpoint):
    model, batch = _seeded_model_and_batch(viewpoint=viewpoint)
    t = batch["targets"]
    both = model(batch["image"], t)
    pos_second = t["pos"][1].clone()
    t["pos"][1] = False
    first_only = model(batch["image"], t)
    t["pos"][1] = pos_second
    t["t_alpha"][1][pos_second] = UNKNOWN_ALPHA  # the second image's cars: heading unknown
    unknown = model(batch["image"], t)
    assert unknown["loss_viewpoint"].item() == pytest.approx(first_only["loss_viewpoint"].item())
    for name in ("loss_obj", "loss_box", "loss_depth", "loss_dims"):  # the rest is unchanged
        assert unknown[name].item() == pytest.approx(both[name].item())
    t["t_alpha"][t["pos"]] = UNKNOWN_ALPHA
    none = model(batch["image"], t)
    assert none["loss_viewpoint"].item() == 0.0
    none["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_incomplete_labels_give_no_background_loss():
    model, batch = _seeded_model_and_batch()
    both = model(batch["image"], batch["targets"])
    batch["targets"]["negatives"] = torch.tensor([True, False])
    first = model(batch["image"], batch["targets"])
    batch["targets"]["negatives"] = torch.tensor([False, False])
    none = model(batch["image"], batch["targets"])
    assert none["loss_noobj"].item() == 0.0
    assert 0.0 < first["loss_noobj"].item() < both["loss_noobj"].item()
    for name in ("loss_obj", "loss_box", "loss_depth", "loss_viewpoint"):  # positives unchanged
        assert none[name].item() == pytest.approx(both[name].item())


def test_overfits_a_fixed_batch():
    """A few dozen Adam steps on two images: loss falls and the cars come out of the decoder."""
    config = small_config()
    config.model = dataclasses.replace(config.model, anchors=(4.0, 8.0, 16.0, 32.0, 64.0))
    torch.manual_seed(0)
    model = build_model(config.model, config.loss)
    batch, camera, box = _batch(config, n_images=2)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(120):
        losses = model(batch["image"], batch["targets"])
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        first = first if first is not None else losses["loss"].item()
    assert losses["loss"].item() < first - 3.0
    model.train(False)
    with torch.inference_mode():
        raw = model(batch["image"]).numpy()
    dets = decode(raw[0], config.model.spec(), camera, box, score_threshold=0.3)
    assert len(dets) >= 2
