"""The one box coder (torch): ground truth → dense targets, and raw output → boxes.

Shared by training (targets, the loss's ignore mask), evaluation and export tests. Its numpy
twin for deployment is :func:`mapping.contracts.decoding.decode_grid`; ``tests/trainer/test_coder.py``
keeps the two equal and checks ``decode(encode(x)) ≈ x``.

Objects in *network space* (what :func:`encode` takes) are dicts of arrays:
``center`` (N, 2) projected 3D box centre, network pixels; ``box`` (N, 4) 2D box x1, y1, x2, y2,
network pixels; ``z_norm`` (N,) depth normalised to ``spec.focal_ref`` (metres); ``dims`` (N, 3)
h, w, l metres; ``alpha`` (N,) radians; ``class_id`` (N,) int.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from mapping.contracts.decoding import EXP_CLIP, LOGVAR_CLIP
from mapping.contracts.detections import Detection
from mapping.contracts.model_spec import ModelSpec
from mapping.geometry.camera import Camera, project_points

__all__ = ["decode", "decode_boxes", "encode", "labels_to_objects", "targets_to_raw"]

TARGET_KEYS = ("pos", "t_center", "t_box", "t_depth", "t_dims", "t_alpha", "t_class")


def labels_to_objects(
    labels: list[Detection], camera: Camera, affine: np.ndarray, spec: ModelSpec
) -> dict[str, np.ndarray]:
    """KITTI labels of an image → network-space objects of the classes in ``spec``.

    Args:
        labels: the image's labels (other classes are dropped).
        camera: the image's camera (original pixels).
        affine: (3, 3) map from original pixels to network pixels (scale, translation, and
            optionally a horizontal mirror: then the labels and camera must be mirrored too).
        spec: the model's spec.

    Returns:
        network-space objects (see the module doc), float64 / int64 arrays.
    """
    keep = [d for d in labels if d.type in spec.class_names]
    n = len(keep)
    if n == 0:
        return {
            "center": np.zeros((0, 2)),
            "box": np.zeros((0, 4)),
            "z_norm": np.zeros(0),
            "dims": np.zeros((0, 3)),
            "alpha": np.zeros(0),
            "class_id": np.zeros(0, dtype=np.int64),
        }
    dims = np.array([d.dims for d in keep], dtype=np.float64)
    location = np.array([d.location for d in keep], dtype=np.float64)
    center_cam = location - np.stack([np.zeros(n), dims[:, 0] / 2, np.zeros(n)], axis=1)
    P_net = affine @ camera.P
    uv, w = project_points(P_net, center_cam)
    f_net = abs(P_net[0, 0])
    bbox = np.array([d.bbox for d in keep], dtype=np.float64)
    corners = np.stack([bbox[:, [0, 1]], bbox[:, [2, 3]]], axis=1)  # (N, 2, 2)
    corners = corners @ affine[:2, :2].T + affine[:2, 2]
    box = np.concatenate([corners.min(axis=1), corners.max(axis=1)], axis=1)
    return {
        "center": uv,
        "box": box,
        "z_norm": w * spec.focal_ref / f_net,
        "dims": dims,
        "alpha": np.array([d.alpha for d in keep], dtype=np.float64),
        "class_id": np.array([spec.class_names.index(d.type) for d in keep], dtype=np.int64),
    }


def encode(
    objects: dict[str, np.ndarray],
    spec: ModelSpec,
    min_height: float = 0.0,
    min_depth: float = 0.0,
) -> dict[str, torch.Tensor]:
    """Assigns objects to predictors and computes their regression targets.

    An object goes to the cell of its projected 3D centre and to the predictor of the nearest
    anchor depth (in log depth). Nearer objects are assigned first; an object whose predictor is
    taken moves to the next-nearest free anchor of that cell, else it is dropped as a positive.
    Objects whose centre falls outside the input, smaller than ``min_height`` pixels or nearer
    than ``min_depth`` metres are not positives.

    Returns:
        ``pos`` (rows, cols, K) bool; ``t_center`` (…, 2) offsets in the cell, [0, 1);
        ``t_box`` (…, 4) log(edge distance / ref_k) for left, top, right, bottom;
        ``t_depth`` (…) log(z_norm / anchor_k); ``t_dims`` (…, 3) log(dims / mean);
        ``t_alpha`` (…) radians; ``t_class`` (…) int64.
    """
    rows, cols = spec.grid
    k_n = spec.num_anchors
    pos = np.zeros((rows, cols, k_n), dtype=bool)
    t_center = np.zeros((rows, cols, k_n, 2), dtype=np.float32)
    t_box = np.zeros((rows, cols, k_n, 4), dtype=np.float32)
    t_depth = np.zeros((rows, cols, k_n), dtype=np.float32)
    t_dims = np.zeros((rows, cols, k_n, 3), dtype=np.float32)
    t_alpha = np.zeros((rows, cols, k_n), dtype=np.float32)
    t_class = np.zeros((rows, cols, k_n), dtype=np.int64)
    log_anchors = np.log(np.array(spec.anchors))
    mean_dims = np.array(spec.mean_dims)
    center, box, z = objects["center"], objects["box"], objects["z_norm"]
    for n in np.argsort(z, kind="stable"):
        u, v = center[n]
        if not (np.isfinite(u) and np.isfinite(v) and 0 <= u < cols * spec.stride):
            continue
        if not (0 <= v < rows * spec.stride) or z[n] < min_depth:
            continue
        if box[n, 3] - box[n, 1] < min_height:
            continue
        i, j = int(v // spec.stride), int(u // spec.stride)
        free = [k for k in np.argsort(np.abs(log_anchors - math.log(z[n])))[:2] if not pos[i, j, k]]
        if not free:
            continue
        k = int(free[0])
        ref = spec.box_ref * spec.focal_ref / spec.anchors[k]
        edges = np.array([u - box[n, 0], v - box[n, 1], box[n, 2] - u, box[n, 3] - v])
        pos[i, j, k] = True
        t_center[i, j, k] = (u / spec.stride - j, v / spec.stride - i)
        t_box[i, j, k] = np.log(np.maximum(edges, 0.5) / ref)
        t_depth[i, j, k] = math.log(z[n]) - log_anchors[k]
        cls = int(objects["class_id"][n])
        t_dims[i, j, k] = np.log(objects["dims"][n] / mean_dims[cls])
        t_alpha[i, j, k] = objects["alpha"][n]
        t_class[i, j, k] = cls
    out = {
        "pos": pos,
        "t_center": t_center,
        "t_box": t_box,
        "t_depth": t_depth,
        "t_dims": t_dims,
        "t_alpha": t_alpha,
        "t_class": t_class,
    }
    return {key: torch.from_numpy(value) for key, value in out.items()}


def _logit(p: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    p = p.clamp(eps, 1 - eps)
    return torch.log(p) - torch.log1p(-p)


def targets_to_raw(targets: dict[str, torch.Tensor], spec: ModelSpec) -> torch.Tensor:
    """The raw output (rows, cols, K, C) that decodes exactly to the encoded objects.

    Positives get objectness +20, everything else −20. The inverse of the output activations;
    used by the round-trip tests (and handy to debug targets with the real decoder).
    """
    pos = targets["pos"]
    raw = torch.zeros((*pos.shape, spec.num_channels), dtype=torch.float64)
    ch = spec.channel
    raw[..., ch("obj")] = torch.where(pos, 20.0, -20.0).double()
    raw[..., ch("cx")] = _logit(targets["t_center"][..., 0].double())
    raw[..., ch("cy")] = _logit(targets["t_center"][..., 1].double())
    for e, name in enumerate(("left", "top", "right", "bottom")):
        raw[..., ch(name)] = targets["t_box"][..., e].double()
    raw[..., ch("depth")] = targets["t_depth"].double()
    for e, name in enumerate(("h", "w", "l")):
        raw[..., ch(name)] = targets["t_dims"][..., e].double()
    alpha = targets["t_alpha"].double()
    if spec.viewpoint == "multibin":
        b, residual = _bin_and_residual(alpha, spec)
        for bb in range(spec.num_bins):
            raw[..., ch(f"bin{bb}")] = torch.where(b == bb, 10.0, -10.0).double()
            raw[..., ch(f"sin{bb}")] = torch.sin(residual)
            raw[..., ch(f"cos{bb}")] = torch.cos(residual)
    else:
        raw[..., ch("sin")] = torch.sin(alpha)
        raw[..., ch("cos")] = torch.cos(alpha)
    if len(spec.class_names) > 1:
        for c in range(len(spec.class_names)):
            raw[..., ch(f"cls{c}")] = torch.where(targets["t_class"] == c, 10.0, -10.0).double()
    return raw


def _bin_and_residual(alpha: torch.Tensor, spec: ModelSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest multibin bin of each angle and the residual to its centre (radians)."""
    centers = torch.as_tensor(spec.bin_centers(), dtype=alpha.dtype)
    diff = _wrap(alpha[..., None] - centers)  # (..., B)
    b = diff.abs().argmin(dim=-1)
    return b, diff.gather(-1, b[..., None])[..., 0]


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def decode(raw: torch.Tensor, spec: ModelSpec) -> dict[str, torch.Tensor]:
    """Torch twin of :func:`mapping.contracts.decoding.decode_grid`, batched.

    Args:
        raw: (B, rows, cols, K, C) network output.

    Returns:
        dict over the P = rows·cols·K predictors of each image: ``score`` (B, P),
        ``class_id`` (B, P), ``center`` (B, P, 2), ``box`` (B, P, 4), ``z_norm`` (B, P),
        ``dims`` (B, P, 3), ``alpha`` (B, P), ``logvar_depth`` (B, P), ``logvar_alpha`` (B, P).
    """
    if raw.ndim != 5 or tuple(raw.shape[1:]) != spec.output_shape:
        raise ValueError(f"raw: expected shape (B, {spec.output_shape}), got {tuple(raw.shape)}")
    b_n, rows, cols, k_n, _ = raw.shape
    ch = spec.channel
    dev, dt = raw.device, raw.dtype
    ii = torch.arange(rows, device=dev, dtype=dt).view(1, rows, 1, 1)
    jj = torch.arange(cols, device=dev, dtype=dt).view(1, 1, cols, 1)
    anchors = torch.tensor(spec.anchors, device=dev, dtype=dt).view(1, 1, 1, k_n)

    def ex(name: str) -> torch.Tensor:
        return torch.exp(raw[..., ch(name)].clamp(-EXP_CLIP, EXP_CLIP))

    score = torch.sigmoid(raw[..., ch("obj")])
    n_classes = len(spec.class_names)
    if n_classes > 1:
        probs = torch.softmax(raw[..., [ch(f"cls{c}") for c in range(n_classes)]], dim=-1)
        best, class_id = probs.max(dim=-1)
        score = score * best
    else:
        class_id = torch.zeros(score.shape, dtype=torch.int64, device=dev)
    u = (jj + torch.sigmoid(raw[..., ch("cx")])) * spec.stride
    v = (ii + torch.sigmoid(raw[..., ch("cy")])) * spec.stride
    ref = spec.box_ref * spec.focal_ref / anchors
    box = torch.stack(
        [u - ex("left") * ref, v - ex("top") * ref, u + ex("right") * ref, v + ex("bottom") * ref],
        dim=-1,
    )
    mean_dims = torch.tensor(spec.mean_dims, device=dev, dtype=dt)[class_id]
    dims_raw = torch.stack([raw[..., ch(n)] for n in ("h", "w", "l")], dim=-1)
    dims = mean_dims * torch.exp(dims_raw.clamp(-EXP_CLIP, EXP_CLIP))
    if spec.viewpoint == "multibin":
        nb = spec.num_bins
        best_bin = raw[..., [ch(f"bin{b}") for b in range(nb)]].argmax(dim=-1, keepdim=True)
        sin = raw[..., [ch(f"sin{b}") for b in range(nb)]].gather(-1, best_bin)[..., 0]
        cos = raw[..., [ch(f"cos{b}") for b in range(nb)]].gather(-1, best_bin)[..., 0]
        centers = torch.as_tensor(spec.bin_centers(), device=dev, dtype=dt)
        alpha = _wrap(centers[best_bin[..., 0]] + torch.atan2(sin, cos))
    else:
        alpha = _wrap(torch.atan2(raw[..., ch("sin")], raw[..., ch("cos")]))
    out = {
        "score": score,
        "class_id": class_id,
        "center": torch.stack([u.expand_as(score), v.expand_as(score)], dim=-1),
        "box": box,
        "z_norm": anchors * ex("depth"),
        "dims": dims,
        "alpha": alpha,
        "logvar_depth": raw[..., ch("logvar_depth")].clamp(-LOGVAR_CLIP, LOGVAR_CLIP),
        "logvar_alpha": raw[..., ch("logvar_alpha")].clamp(-LOGVAR_CLIP, LOGVAR_CLIP),
    }
    p = rows * cols * k_n
    return {key: val.reshape(b_n, p, *val.shape[4:]) for key, val in out.items()}


def decode_boxes(raw: torch.Tensor, spec: ModelSpec) -> torch.Tensor:
    """Only the 2D boxes of :func:`decode` (B, P, 4), network pixels (cheap; for the loss)."""
    b_n, rows, cols, k_n, _ = raw.shape
    ch = spec.channel
    dev, dt = raw.device, raw.dtype
    ii = torch.arange(rows, device=dev, dtype=dt).view(1, rows, 1, 1)
    jj = torch.arange(cols, device=dev, dtype=dt).view(1, 1, cols, 1)
    ref = spec.box_ref * spec.focal_ref / torch.tensor(spec.anchors, device=dev, dtype=dt)
    u = (jj + torch.sigmoid(raw[..., ch("cx")])) * spec.stride
    v = (ii + torch.sigmoid(raw[..., ch("cy")])) * spec.stride
    edges = torch.exp(raw[..., ch("left") : ch("bottom") + 1].clamp(-EXP_CLIP, EXP_CLIP))
    edges = edges * ref.view(1, 1, 1, k_n, 1)  # (B, rows, cols, K, 4)
    box = torch.stack([u - edges[..., 0], v - edges[..., 1], u + edges[..., 2], v + edges[..., 3]])
    return box.permute(1, 2, 3, 4, 0).reshape(b_n, rows * cols * k_n, 4)
