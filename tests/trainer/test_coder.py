"""trainer.coder: round trip through the real numpy decoder, and torch/numpy decoder parity."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mapping.contracts.decoding import Letterbox, decode, decode_grid, letterbox_camera
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import wrap_angle
from trainer.coder import decode as decode_torch
from trainer.coder import encode, labels_to_objects, targets_to_raw

from .conftest import random_cars, small_config

CAMERAS = {
    "kitti": Camera.from_P(
        [721.5377, 0, 609.5593, 44.85728, 0, 721.5377, 172.854, 0.2163791, 0, 0, 1, 0.002745884],
        1242,
        375,
    ),
    "long_focal": Camera.from_K([1400.0, 0, 640, 0, 1400.0, 200, 0, 0, 1], 1280, 400),
    "short_focal": Camera.from_K([350.0, 0, 320, 0, 350.0, 120, 0, 0, 1], 640, 240),
}


@pytest.mark.parametrize("viewpoint", ["multibin", "sincos"])
@pytest.mark.parametrize("camera_name", sorted(CAMERAS))
def test_encode_decode_round_trip(camera_name, viewpoint):
    camera = CAMERAS[camera_name]
    spec = small_config(viewpoint=viewpoint, anchors=(4.0, 8.0, 16.0, 32.0, 64.0)).model.spec()
    rng = np.random.default_rng(1)
    cars = random_cars(rng, camera, 4)
    box = Letterbox.fit(camera.width, camera.height, spec)
    affine = np.array([[box.scale, 0, box.pad_x], [0, box.scale, box.pad_y], [0, 0, 1.0]])
    objects = labels_to_objects(cars, camera, affine, spec)
    targets = encode(objects, spec)
    assert int(targets["pos"].sum()) == len(cars)  # none lost (distinct cells or anchors)
    raw = targets_to_raw(targets, spec).numpy()
    dets = decode(raw, spec, camera, box, score_threshold=0.5, nms_iou=1.0)
    assert len(dets) == len(cars)
    for car in cars:
        det = min(dets, key=lambda d: np.linalg.norm(np.subtract(d.location, car.location)))
        np.testing.assert_allclose(det.location, car.location, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(det.dims, car.dims, rtol=1e-5)
        bbox_clipped = np.clip(car.bbox, 0, [camera.width - 1, camera.height - 1] * 2)
        np.testing.assert_allclose(det.bbox, bbox_clipped, atol=2e-3)
        assert abs(wrap_angle(det.alpha - car.alpha)) < 1e-5
        assert abs(wrap_angle(det.rotation_y - car.rotation_y)) < 1e-4


def test_net_camera_matches_letterbox():
    camera = CAMERAS["kitti"]
    spec = small_config().model.spec()
    box = Letterbox.fit(camera.width, camera.height, spec)
    net = letterbox_camera(camera, box, spec)
    assert net.fx == pytest.approx(camera.fx * box.scale)
    assert (net.width, net.height) == (spec.input_width, spec.input_height)


def test_collision_moves_to_next_anchor_and_respects_filters():
    spec = small_config(anchors=(5.0, 10.0, 20.0, 40.0)).model.spec()
    objects = {
        "center": np.array([[100.0, 50.0], [101.0, 51.0], [102.0, 52.0], [103, 53], [-5, 50]]),
        "box": np.array([[90.0, 40, 110, 60]] * 4 + [[0, 40, 10, 60]]),
        "z_norm": np.array([10.0, 11.0, 12.0, 0.5, 10.0]),
        "dims": np.ones((5, 3)),
        "alpha": np.zeros(5),
        "class_id": np.zeros(5, dtype=np.int64),
    }
    targets = encode(objects, spec, min_depth=1.0)
    pos = targets["pos"].numpy()
    i, j = 50 // 16, 100 // 16
    # The nearest (10 m) takes anchor 10; 11 m moves to its second choice (20 m); 12 m has no
    # free choice among its two nearest; 0.5 m is below min_depth; u = -5 is outside the input.
    assert pos.sum() == 2
    assert pos[i, j].tolist() == [False, True, True, False]
    np.testing.assert_allclose(targets["t_depth"][i, j, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(targets["t_depth"][i, j, 2], np.log(11 / 20), atol=1e-6)
    np.testing.assert_allclose(targets["t_center"][i, j, 1], [100 / 16 - j, 50 / 16 - i], atol=1e-6)


@pytest.mark.parametrize("viewpoint", ["multibin", "sincos"])
def test_torch_decoder_matches_numpy(viewpoint):
    spec = small_config(viewpoint=viewpoint).model.spec()
    generator = torch.Generator().manual_seed(0)
    raw = torch.randn((2, *spec.output_shape), generator=generator, dtype=torch.float64) * 2
    out = decode_torch(raw, spec)
    for b in range(2):
        ref = decode_grid(raw[b].numpy(), spec)
        for key, value in ref.items():
            got = out[key][b].numpy()
            if key == "alpha":
                np.testing.assert_allclose(wrap_angle(got - value), 0.0, atol=1e-9)
            else:
                np.testing.assert_allclose(got, value, rtol=1e-9, atol=1e-9, err_msg=key)


def test_empty_labels_encode_to_no_positives():
    spec = small_config().model.spec()
    objects = labels_to_objects([], CAMERAS["kitti"], np.eye(3), spec)
    targets = encode(objects, spec)
    assert not targets["pos"].any()
    assert targets["t_box"].shape == (*spec.grid, spec.num_anchors, 4)


def test_decode_boxes_matches_full_decoder():
    from trainer.coder import decode_boxes

    spec = small_config().model.spec()
    raw = torch.randn((2, *spec.output_shape), generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(decode_boxes(raw, spec), decode_torch(raw, spec)["box"])
