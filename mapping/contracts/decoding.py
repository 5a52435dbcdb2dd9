"""Decoding the detector's output tensor into KITTI detections (numpy + OpenCV, no torch).

This is the consumer side of **the ONNX contract** (:mod:`mapping.contracts.model_spec`: the
network's input and output layout and the constants its metadata carries);
:mod:`trainer.export` is the producer and :mod:`trainer.coder` the torch twin used in training
(a parity test keeps the two equal). :func:`preprocess` letterboxes an image as the network
expects it, :func:`decode` turns its raw output into detections, :func:`nms` keeps the best.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from mapping.contracts.detections import Detection
from mapping.contracts.model_spec import ModelSpec
from mapping.geometry.boxes import float3, float4, iou_2d
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import wrap_angle

# Raw values are clipped to ±EXP_CLIP before exp() so a wild output cannot overflow.
EXP_CLIP = 12.0
LOGVAR_CLIP = 20.0


@dataclass(frozen=True)
class Letterbox:
    """How an original image was mapped to the network input: ``u_net = scale·u + pad_x``.

    Coordinates are continuous (pixel centres at half-integers), as in
    :meth:`mapping.geometry.camera.Camera.scaled`.
    """

    scale: float
    pad_x: int
    pad_y: int

    @classmethod
    def fit(cls, width: int, height: int, spec: ModelSpec) -> Letterbox:
        """The letterbox of a ``width × height`` image into the spec's input size."""
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}×{height}")
        scale = min(spec.input_width / width, spec.input_height / height)
        new_w, new_h = _resized_size(width, height, scale, spec)
        return cls(scale, (spec.input_width - new_w) // 2, (spec.input_height - new_h) // 2)

    def to_network(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) original pixels → network pixels."""
        return np.asarray(uv, dtype=np.float64) * self.scale + np.array([self.pad_x, self.pad_y])

    def to_original(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) network pixels → original pixels."""
        return (np.asarray(uv, dtype=np.float64) - np.array([self.pad_x, self.pad_y])) / self.scale


def _resized_size(width: int, height: int, scale: float, spec: ModelSpec) -> tuple[int, int]:
    new_w = min(spec.input_width, max(1, round(width * scale)))
    new_h = min(spec.input_height, max(1, round(height * scale)))
    return new_w, new_h


def letterbox_camera(camera: Camera, letterbox: Letterbox, spec: ModelSpec) -> Camera:
    """The camera of the network input: ``A @ P`` with A the letterbox's affine map."""
    A = np.array(
        [
            [letterbox.scale, 0.0, letterbox.pad_x],
            [0.0, letterbox.scale, letterbox.pad_y],
            [0, 0, 1],
        ]
    )
    return Camera(A @ camera.P, spec.input_width, spec.input_height)


def preprocess(image_bgr: np.ndarray, spec: ModelSpec) -> tuple[np.ndarray, Letterbox]:
    """Letterboxes an OpenCV image into the network input.

    The image is resized by one factor (area interpolation when shrinking; the resized size is
    rounded to whole pixels, which shifts the far edge of the non-limiting axis by < 0.5 px),
    centred and padded with ``spec.pad_value`` (:func:`letterbox_uint8`, as in training).

    Args:
        image_bgr: (H, W, 3) uint8 BGR image.
        spec: the model's spec.

    Returns:
        (1, 3, input_height, input_width) float32 RGB in [0, 1], and the letterbox used.
    """
    image_bgr = np.asarray(image_bgr)
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise ValueError(f"image_bgr: expected shape (H, W, 3), got {image_bgr.shape}")
    if image_bgr.dtype != np.uint8:
        raise ValueError(f"image_bgr: expected dtype uint8, got {image_bgr.dtype}")
    height, width = image_bgr.shape[:2]
    box = Letterbox.fit(width, height, spec)
    canvas = letterbox_uint8(image_bgr, box, spec)
    # BGR → RGB, × 1/255 in float32 and HWC → NCHW in one pass (the same values as
    # ``canvas[..., ::-1].astype(np.float32) * np.float32(1 / 255)`` transposed).
    return cv2.dnn.blobFromImage(canvas, 1.0 / 255.0, swapRB=True, crop=False), box


def letterbox_uint8(image_bgr: np.ndarray, box: Letterbox, spec: ModelSpec) -> np.ndarray:
    """(H, W, 3) uint8 → (input_height, input_width, 3) uint8 letterboxed, same channel order."""
    height, width = image_bgr.shape[:2]
    new_w, new_h = _resized_size(width, height, box.scale, spec)
    interp = cv2.INTER_AREA if box.scale < 1.0 else cv2.INTER_LINEAR
    resized = cv2.resize(image_bgr, (new_w, new_h), interpolation=interp)
    fill = round(spec.pad_value * 255.0)
    canvas = np.full((spec.input_height, spec.input_width, 3), fill, dtype=np.uint8)
    canvas[box.pad_y : box.pad_y + new_h, box.pad_x : box.pad_x + new_w] = resized
    return canvas


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # overflow-free logistic


def _softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def _flat_output(raw: np.ndarray, spec: ModelSpec) -> np.ndarray:
    """(rows, cols, K, C) or (1, rows, cols, K, C) → (P, C) float64, shape checked."""
    raw = np.asarray(raw)
    if raw.ndim == 5 and raw.shape[0] == 1:
        raw = raw[0]
    if raw.shape != spec.output_shape:
        raise ValueError(
            f"raw: expected shape {spec.output_shape} (or with batch 1), got {raw.shape}"
        )
    return raw.reshape(-1, raw.shape[-1])


def _scores(r: np.ndarray, spec: ModelSpec) -> tuple[np.ndarray, np.ndarray]:
    """(score (P,), class_id (P,)) of (P, C) raw predictors."""
    ch = spec.channels
    score = _sigmoid(r[:, ch.index("obj")].astype(np.float64))
    n_classes = len(spec.class_names)
    if n_classes == 1:
        return score, np.zeros(len(r), dtype=np.int64)
    probs = _softmax(r[:, [ch.index(f"cls{c}") for c in range(n_classes)]].astype(np.float64))
    return score * probs.max(axis=1), probs.argmax(axis=1)


def decode_grid(
    raw: np.ndarray, spec: ModelSpec, select: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Applies the output activations to every predictor, in network-input space.

    Args:
        raw: (rows, cols, K, C) or (1, rows, cols, K, C) one image's output.
        spec: the model's spec.
        select: indices (into the P predictors) to decode; None: all. The result is the
            rows ``select`` of the full one (each predictor is decoded on its own).

    Returns:
        dict of arrays over the P = rows·cols·K predictors (row-major over rows, cols, K), or
        over ``select``:
        ``score`` (P,), ``class_id`` (P,) int, ``center`` (P, 2) projected 3D centre (net px),
        ``box`` (P, 4) x1, y1, x2, y2 (net px), ``z_norm`` (P,) metres at ``focal_ref``,
        ``dims`` (P, 3) h, w, l metres, ``alpha`` (P,) radians, ``logvar_depth`` (P,),
        ``logvar_alpha`` (P,).
    """
    r = _flat_output(raw, spec)
    rows, cols, n_anchors, _ = spec.output_shape
    p = np.arange(len(r)) if select is None else np.asarray(select, dtype=np.int64)
    r = r[p].astype(np.float64)  # (P', C)
    ii, jj, kk = np.unravel_index(p, (rows, cols, n_anchors))
    ch = {name: i for i, name in enumerate(spec.channels)}
    anchors = np.array(spec.anchors)

    def ex(name: str) -> np.ndarray:
        return np.exp(np.clip(r[:, ch[name]], -EXP_CLIP, EXP_CLIP))

    score, class_id = _scores(r, spec)
    u = (jj + _sigmoid(r[:, ch["cx"]])) * spec.stride
    v = (ii + _sigmoid(r[:, ch["cy"]])) * spec.stride
    ref = spec.box_ref * spec.focal_ref / anchors[kk]
    box = np.stack(
        [u - ex("left") * ref, v - ex("top") * ref, u + ex("right") * ref, v + ex("bottom") * ref],
        axis=1,
    )
    mean_dims = np.array(spec.mean_dims)[class_id]
    dims = mean_dims * np.exp(np.clip(r[:, [ch["h"], ch["w"], ch["l"]]], -EXP_CLIP, EXP_CLIP))
    if spec.viewpoint == "multibin":
        nb = spec.num_bins
        best = r[:, [ch[f"bin{b}"] for b in range(nb)]].argmax(axis=1)
        sin = r[np.arange(len(r)), np.array([ch[f"sin{b}"] for b in range(nb)])[best]]
        cos = r[np.arange(len(r)), np.array([ch[f"cos{b}"] for b in range(nb)])[best]]
        alpha = wrap_angle(spec.bin_centers()[best] + np.arctan2(sin, cos))
    else:
        alpha = wrap_angle(np.arctan2(r[:, ch["sin"]], r[:, ch["cos"]]))
    return {
        "score": score,
        "class_id": class_id,
        "center": np.stack([u, v], axis=1),
        "box": box,
        "z_norm": anchors[kk] * ex("depth"),
        "dims": dims,
        "alpha": np.asarray(alpha, dtype=np.float64).reshape(-1),
        "logvar_depth": np.clip(r[:, ch["logvar_depth"]], -LOGVAR_CLIP, LOGVAR_CLIP),
        "logvar_alpha": np.clip(r[:, ch["logvar_alpha"]], -LOGVAR_CLIP, LOGVAR_CLIP),
    }


# Depth-aware NMS (see nms()): on 300 held-out synthetic source frames (shipped model,
# `selfsup3d eval --nms-depth-rel 0` vs the default) it raises AP from 0.889 to 0.900 at
# precision 0.955 (plain 2D NMS: 0.976) — parked cars in a row overlap in 2D beyond 0.5 IoU.
NMS_DEPTH_REL = 0.2


def nms(
    boxes: np.ndarray,
    scores: np.ndarray,
    iou_threshold: float,
    max_keep: int | None = None,
    depths: np.ndarray | None = None,
    depth_rel: float | None = None,
) -> np.ndarray:
    """Greedy non-maximum suppression, optionally depth-aware.

    Args:
        boxes: (N, 4) x1, y1, x2, y2.
        scores: (N,).
        iou_threshold: a box is dropped when its IoU with a kept, higher-scoring box exceeds this.
        max_keep: keep at most this many.
        depths: (N,) predicted depths; with ``depth_rel``, a box is dropped only when its depth
            is also within ``depth_rel`` × the kept box's depth of it — two overlapping boxes
            at clearly different depths are an occluder and the car behind it (parked cars in
            a row), not one car found twice.
        depth_rel: see ``depths`` (None: plain 2D NMS).

    Returns:
        (M,) int64 indices of the kept boxes, by descending score.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(boxes) != len(scores):
        raise ValueError(f"boxes, scores: expected the same N, got {len(boxes)}, {len(scores)}")
    if depths is not None:
        depths = np.asarray(depths, dtype=np.float64).reshape(-1)
        if len(depths) != len(boxes):
            raise ValueError(f"depths: expected {len(boxes)} values, got {len(depths)}")
    order = np.argsort(-scores, kind="stable")
    if depth_rel is None:
        depths, depth_rel = None, 0.0  # depth_rel is read only with depths
    if len(order) <= _NMS_MATRIX_MAX:
        keep = _nms_matrix(boxes, order, iou_threshold, max_keep, depths, depth_rel)
    else:
        keep = _nms_greedy(boxes, order, iou_threshold, max_keep, depths, depth_rel)
    return np.array(keep, dtype=np.int64)


_NMS_MATRIX_MAX = 256  # boxes up to which NMS takes every pair's IoU at once (≤ 0.5 MB a matrix)


def _nms_matrix(
    boxes: np.ndarray,
    order: np.ndarray,
    iou_threshold: float,
    max_keep: int | None,
    depths: np.ndarray | None,
    depth_rel: float,
) -> list[int]:
    """Greedy NMS from every pair's IoU at once (few boxes): the same keeps as
    :func:`_nms_greedy`, in one vectorised step instead of one per kept box."""
    b = boxes[order]
    suppress = iou_2d(b, b) > iou_threshold
    if depths is not None:
        d = depths[order]
        suppress &= np.abs(d[None, :] - d[:, None]) <= depth_rel * np.abs(d)[:, None]
    gone = np.zeros(len(order), dtype=bool)
    keep: list[int] = []
    for k in range(len(order)):
        if gone[k]:
            continue
        if max_keep is not None and len(keep) >= max_keep:
            break
        keep.append(int(order[k]))
        gone |= suppress[k]
    return keep


def _nms_greedy(
    boxes: np.ndarray,
    order: np.ndarray,
    iou_threshold: float,
    max_keep: int | None,
    depths: np.ndarray | None,
    depth_rel: float,
) -> list[int]:
    """Greedy NMS one kept box at a time (memory linear in the boxes)."""
    keep: list[int] = []
    while order.size and (max_keep is None or len(keep) < max_keep):
        i, rest = order[0], order[1:]
        keep.append(int(i))
        suppress = iou_2d(boxes[i : i + 1], boxes[rest])[0] > iou_threshold
        if depths is not None:
            suppress &= np.abs(depths[rest] - depths[i]) <= depth_rel * abs(depths[i])
        order = rest[~suppress]
    return keep


def decode(
    raw: np.ndarray,
    spec: ModelSpec,
    camera: Camera,
    letterbox: Letterbox,
    score_threshold: float = 0.5,
    nms_iou: float = 0.5,
    max_detections: int = 100,
    nms_depth_rel: float | None = NMS_DEPTH_REL,
) -> list[Detection]:
    """One image's network output → KITTI detections in the original image's camera frame.

    Args:
        raw: (rows, cols, K, C) or (1, rows, cols, K, C), the image's slice of ``raw``.
        spec: the model's spec.
        camera: the ORIGINAL image's camera (its P and size).
        letterbox: how that image was letterboxed (from :func:`preprocess`).
        score_threshold: minimum score kept.
        nms_iou: 2D IoU above which lower-scoring boxes (of the same class) are suppressed.
        max_detections: at most this many detections (highest scores).
        nms_depth_rel: depth-aware NMS (see :func:`nms`); None: plain 2D NMS.

    Returns:
        Detections sorted by descending score: 2D boxes in original pixels (clipped to the
        image), 3D boxes in the camera frame, ``alpha``/``rotation_y``, ``score``,
        ``sigma_depth`` (metres) and ``sigma_alpha`` (radians).
    """
    # Only the predictors above the threshold are decoded (a few of the thousands).
    candidates = np.flatnonzero(_scores(_flat_output(raw, spec), spec)[0] >= score_threshold)
    if candidates.size == 0:
        return []
    grid = decode_grid(raw, spec, candidates)  # over the candidates, in their order
    # Class-aware NMS: offset each class's boxes so that they never overlap another's.
    offset = grid["class_id"][:, None] * (4.0 * (spec.input_width + spec.input_height))
    boxes = grid["box"] + offset
    kept = nms(boxes, grid["score"], nms_iou, max_detections, grid["z_norm"], nms_depth_rel)
    if kept.size == 0:
        return []
    f_net = camera.fx * letterbox.scale
    depth_w = grid["z_norm"][kept] * f_net / spec.focal_ref  # (M,) camera-2 depth
    uv = letterbox.to_original(grid["center"][kept])  # (M, 2)
    box = letterbox.to_original(grid["box"][kept].reshape(-1, 2)).reshape(-1, 4)
    box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0.0, camera.width - 1.0)
    box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0.0, camera.height - 1.0)
    # Back-project the centre: P[:, :3] X + P[:, 3] = w (u, v, 1).
    rhs = np.stack([uv[:, 0] * depth_w, uv[:, 1] * depth_w, depth_w], axis=1) - camera.P[:, 3]
    center_cam = np.linalg.solve(camera.P[:, :3], rhs.T).T  # (M, 3)
    dims = grid["dims"][kept]
    location = center_cam + np.stack([np.zeros(len(kept)), dims[:, 0] / 2, np.zeros(len(kept))], 1)
    alpha = grid["alpha"][kept]
    rotation_y = wrap_angle(alpha + np.arctan2(location[:, 0], location[:, 2]))
    sigma_depth = depth_w * np.exp(0.5 * grid["logvar_depth"][kept])
    sigma_alpha = np.exp(0.5 * grid["logvar_alpha"][kept])
    detections = []
    for m, p in enumerate(kept):
        detections.append(
            Detection(
                type=spec.class_names[int(grid["class_id"][p])],
                truncated=0.0,
                occluded=0,
                alpha=float(alpha[m]),
                bbox=float4(box[m]),
                dims=float3(dims[m]),
                location=float3(location[m]),
                rotation_y=float(rotation_y[m]),
                score=float(grid["score"][p]),
                sigma_depth=float(sigma_depth[m]),
                sigma_alpha=float(min(sigma_alpha[m], math.pi)),
            )
        )
    return detections
