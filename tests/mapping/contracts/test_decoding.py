"""mapping.contracts.decoding: the ONNX contract's numpy side (spec, letterbox, decode, NMS)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.contracts.decoding import Letterbox, decode, decode_grid, nms, preprocess
from mapping.contracts.model_spec import ModelSpec
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import alpha_from_rotation_y

SPEC = ModelSpec(
    input_width=640,
    input_height=192,
    stride=16,
    anchors=(5.0, 10.0, 20.0, 40.0),
    focal_ref=369.4,
    viewpoint="multibin",
    num_bins=4,
)


def _logit(p: float) -> float:
    return math.log(p / (1 - p))


def _raw_for_car(spec, camera, box, location, dims, rotation_y, bbox):
    """Hand-written inverse of the decoder for one car (independent of trainer.coder)."""
    raw = np.full(spec.output_shape, -30.0)
    ch = spec.channel
    center = np.array(location) - np.array([0.0, dims[0] / 2, 0.0])
    h = camera.P @ np.append(center, 1.0)
    w = h[2]
    u, v = box.to_network(h[:2] / w)
    z_norm = w * spec.focal_ref / (camera.fx * box.scale)
    k = int(np.argmin(np.abs(np.log(np.array(spec.anchors) / z_norm))))
    i, j = int(v // spec.stride), int(u // spec.stride)
    cell = raw[i, j, k]
    cell[:] = 0.0
    cell[ch("obj")] = 5.0
    cell[ch("cx")] = _logit(u / spec.stride - j)
    cell[ch("cy")] = _logit(v / spec.stride - i)
    ref = spec.box_ref * spec.focal_ref / spec.anchors[k]
    (x1, y1), (x2, y2) = box.to_network(np.array(bbox).reshape(2, 2))
    cell[ch("left")], cell[ch("top")] = math.log((u - x1) / ref), math.log((v - y1) / ref)
    cell[ch("right")], cell[ch("bottom")] = math.log((x2 - u) / ref), math.log((y2 - v) / ref)
    cell[ch("depth")] = math.log(z_norm / spec.anchors[k])
    for e, name in enumerate("hwl"):
        cell[ch(name)] = math.log(dims[e] / spec.mean_dims[0][e])
    alpha = float(alpha_from_rotation_y(rotation_y, location[0], location[2]))
    b = int(np.argmin(np.abs(np.angle(np.exp(1j * (alpha - spec.bin_centers()))))))
    residual = alpha - spec.bin_centers()[b]
    cell[ch(f"bin{b}")] = 3.0
    cell[ch(f"sin{b}")], cell[ch(f"cos{b}")] = math.sin(residual), math.cos(residual)
    cell[ch("logvar_depth")] = math.log(0.05**2)
    cell[ch("logvar_alpha")] = math.log(0.1**2)
    return raw, alpha


def test_metadata_round_trip_and_errors():
    meta = SPEC.as_metadata()
    assert all(isinstance(v, str) for v in meta.values())
    assert ModelSpec.from_metadata(meta) == SPEC
    for key in ("anchors", "stride", "input_width", "channels", "mean_dims"):
        broken = {k: v for k, v in meta.items() if k != key}
        with pytest.raises(ValueError, match=repr(key)):
            ModelSpec.from_metadata(broken)
    with pytest.raises(ValueError, match="'anchors'"):
        ModelSpec.from_metadata({**meta, "anchors": "[5, oops"})
    with pytest.raises(ValueError, match="'channels'"):
        ModelSpec.from_metadata({**meta, "viewpoint": "sincos"})


def test_spec_validation():
    with pytest.raises(ValueError, match="multiple of stride"):
        ModelSpec(input_width=650, input_height=192, stride=16, anchors=(5.0,), focal_ref=300)
    with pytest.raises(ValueError, match="ascending"):
        ModelSpec(input_width=640, input_height=192, stride=16, anchors=(9, 5), focal_ref=300)
    assert SPEC.num_channels == 13 + 4 + 8
    assert SPEC.output_shape == (12, 40, 4, 25)


def test_preprocess_letterbox():
    image = np.zeros((375, 1242, 3), dtype=np.uint8)
    image[:, :, 2] = 255  # pure red in BGR
    image[100:120, 600:620] = (255, 0, 0)  # a blue square
    x, box = preprocess(image, SPEC)
    assert x.shape == (1, 3, 192, 640) and x.dtype == np.float32
    assert box.scale == pytest.approx(192 / 375)
    assert box.pad_y == 0 and box.pad_x == (640 - round(1242 * 192 / 375)) // 2
    # RGB order, [0, 1] range, padding filled with pad_value.
    assert x[0, 0, 96, 320] == pytest.approx(1.0) and x[0, 2, 96, 320] == pytest.approx(0.0)
    assert x[0, :, 50, 0] == pytest.approx([0.5, 0.5, 0.5], abs=1 / 255)
    u, v = box.to_network(np.array([610.0, 110.0]))
    assert x[0, 2, round(v), round(u)] == pytest.approx(1.0)
    np.testing.assert_allclose(box.to_original(box.to_network(np.array([3.0, 4.0]))), [3, 4])
    with pytest.raises(ValueError, match="image_bgr"):
        preprocess(np.zeros((10, 10), dtype=np.uint8), SPEC)
    with pytest.raises(ValueError, match="uint8"):
        preprocess(np.zeros((10, 10, 3), dtype=np.float32), SPEC)


def _nms_reference(boxes, scores, thr):
    from mapping.geometry.boxes import iou_2d

    keep = []
    for i in np.argsort(-scores, kind="stable"):
        if all(iou_2d(boxes[i : i + 1], boxes[j : j + 1])[0, 0] <= thr for j in keep):
            keep.append(int(i))
    return keep


@pytest.mark.parametrize("n", [0, 1, 50])
def test_nms_matches_reference(n):
    rng = np.random.default_rng(n)
    xy = rng.uniform(0, 100, (n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(5, 40, (n, 2))], axis=1)
    scores = rng.uniform(size=n)
    assert nms(boxes, scores, 0.5).tolist() == _nms_reference(boxes, scores, 0.5)
    assert len(nms(boxes, scores, 0.5, max_keep=3)) == min(
        3, len(_nms_reference(boxes, scores, 0.5))
    )


def test_depth_aware_nms_keeps_the_car_behind():
    # A parked car and the one behind it: 0.6 IoU in 2D, 20 % apart in depth.
    boxes = np.array([[100.0, 50.0, 200.0, 120.0], [120.0, 52.0, 210.0, 118.0],
                      [102.0, 51.0, 199.0, 121.0]])  # fmt: skip
    scores = np.array([0.9, 0.8, 0.7])
    depths = np.array([20.0, 24.0, 20.5])  # the third is the first one found twice
    assert nms(boxes, scores, 0.5).tolist() == [0]
    assert nms(boxes, scores, 0.5, depths=depths, depth_rel=0.1).tolist() == [0, 1]
    assert nms(boxes, scores, 0.5, depths=depths, depth_rel=0.5).tolist() == [0]
    with pytest.raises(ValueError, match="depths"):
        nms(boxes, scores, 0.5, depths=depths[:2], depth_rel=0.1)


def test_decode_one_car(kitti_camera):
    box = Letterbox.fit(kitti_camera.width, kitti_camera.height, SPEC)
    location, dims, rot = (3.0, 1.6, 17.0), (1.5, 1.7, 4.1), 2.5
    bbox = (700.0, 160.0, 820.0, 230.0)
    raw, alpha = _raw_for_car(SPEC, kitti_camera, box, location, dims, rot, bbox)
    (det,) = decode(raw, SPEC, kitti_camera, box, score_threshold=0.5)
    np.testing.assert_allclose(det.location, location, atol=1e-6)
    np.testing.assert_allclose(det.dims, dims, atol=1e-9)
    np.testing.assert_allclose(det.bbox, bbox, atol=1e-6)
    assert det.rotation_y == pytest.approx(rot, abs=1e-9)
    assert det.alpha == pytest.approx(alpha, abs=1e-9)
    assert det.score == pytest.approx(1 / (1 + math.exp(-5)))
    assert det.sigma_depth == pytest.approx(0.05 * det.location[2], rel=1e-3)
    assert det.sigma_alpha == pytest.approx(0.1)
    assert decode(raw, SPEC, kitti_camera, box, score_threshold=0.999) == []
    assert decode(raw[None], SPEC, kitti_camera, box) == [det]  # batch-1 slice accepted
    with pytest.raises(ValueError, match="raw"):
        decode(raw[:, :-1], SPEC, kitti_camera, box)


def test_decode_depth_scales_with_focal_length():
    """The same pixels through a camera of twice the focal length mean twice the depth."""
    K = np.array([[500.0, 0, 400], [0, 500.0, 150], [0, 0, 1]])
    cam_a = Camera.from_K(K, 800, 300)
    K_long = K.copy()
    K_long[0, 0] = K_long[1, 1] = 1000.0
    cam_b = Camera.from_K(K_long, 800, 300)
    box = Letterbox.fit(800, 300, SPEC)
    raw, _ = _raw_for_car(
        SPEC, cam_a, box, (1.0, 1.5, 12.0), (1.5, 1.6, 3.9), 0.3, (380, 140, 470, 200)
    )
    (det_a,) = decode(raw, SPEC, cam_a, box)
    (det_b,) = decode(raw, SPEC, cam_b, box)
    np.testing.assert_allclose(det_a.location, (1.0, 1.5, 12.0), atol=1e-6)
    np.testing.assert_allclose(det_b.location, (1.0, 1.5, 24.0), atol=1e-6)
    assert det_b.sigma_depth == pytest.approx(2 * det_a.sigma_depth)


def test_decode_grid_sincos_and_classes():
    spec = ModelSpec(
        input_width=64,
        input_height=32,
        stride=16,
        anchors=(10.0,),
        focal_ref=100.0,
        viewpoint="sincos",
        class_names=("Car", "Van"),
        mean_dims=((1.5, 1.6, 3.9), (2.0, 1.9, 5.0)),
    )
    raw = np.zeros(spec.output_shape)
    raw[..., spec.channel("sin")] = 1.0
    raw[..., spec.channel("cos")] = -1.0
    raw[..., spec.channel("cls1")] = 2.0
    grid = decode_grid(raw, spec)
    np.testing.assert_allclose(grid["alpha"], 3 * math.pi / 4)
    assert (grid["class_id"] == 1).all()
    np.testing.assert_allclose(grid["dims"], np.tile([2.0, 1.9, 5.0], (8, 1)))
    p_cls = math.exp(2) / (1 + math.exp(2))
    np.testing.assert_allclose(grid["score"], 0.5 * p_cls)
    # Cell centres: offset 0.5 of a cell at (row, col) = (0, 1) is u = 24, v = 8.
    np.testing.assert_allclose(grid["center"][1], [24.0, 8.0])


@pytest.mark.parametrize("viewpoint, classes", [("multibin", ("Car",)), ("sincos", ("Car", "Van"))])
def test_decode_grid_of_selected_predictors_equals_those_rows(viewpoint, classes):
    spec = ModelSpec(
        input_width=128,
        input_height=64,
        stride=16,
        anchors=(5.0, 20.0),
        focal_ref=300.0,
        viewpoint=viewpoint,
        class_names=classes,
        mean_dims=((1.5, 1.6, 3.9),) * len(classes),
    )
    raw = np.random.default_rng(0).normal(0.0, 2.0, spec.output_shape).astype(np.float32)
    full = decode_grid(raw, spec)
    select = np.array([0, 5, 17, 63])
    part = decode_grid(raw[None], spec, select)
    for key, values in full.items():
        np.testing.assert_array_equal(part[key], values[select], err_msg=key)


def test_preprocess_is_the_canvas_in_rgb_nchw_over_255():
    from mapping.contracts.decoding import letterbox_uint8

    image = np.random.default_rng(1).integers(0, 256, (375, 1242, 3), dtype=np.uint8)
    x, box = preprocess(image, SPEC)
    canvas = letterbox_uint8(image, box, SPEC)
    ref = (canvas[:, :, ::-1].astype(np.float32) * np.float32(1.0 / 255.0)).transpose(2, 0, 1)
    np.testing.assert_array_equal(x[0], ref)
    assert x.flags.c_contiguous
