"""From world-frame landmarks to one frame's KITTI labels.

* Visibility: the landmark's box centre must be at least ``min_depth`` in front of camera 2
  and its projected box (near-plane clipped, :func:`mapping.geometry.boxes.project_boxes`) must
  overlap the image.
* ``truncated``: ``1 − area(box clipped to the image) / area(box unclipped)``, both after
  near-plane clipping: the fraction of the projected box outside the image.
* ``occluded``: the fraction of the landmark's 2D box covered by the boxes of landmarks nearer
  to the camera, sampled on a regular grid inside the box; 0 (< 0.15), 1 (< 0.5), 2 (≥ 0.5).
  Cars covered almost completely (≥ ``hide_coverage``) are not labelled at all.
* Confidence in [0, 1]: ``quality^½ · support · agreement^½ · recency`` with ``quality`` the
  weighted mean detection score of the inlier observations, ``support = 1 − exp(−n / 3)`` for
  ``n`` inlier observations, ``agreement`` the inlier fraction and
  ``recency = 1 − ½ · gap / window`` for a frame ``gap`` frames from the nearest observation.
* Duplicate suppression: two labels of one frame overlapping by IoU ≥ 0.7 keep the more
  confident one (two landmarks for one car must not yield two labels).
"""

from __future__ import annotations

import functools

import numpy as np

from mapping.geometry.boxes import clip_boxes, iou_2d, nan_to_zero, world_boxes_in_camera
from mapping.geometry.camera import Camera

__all__ = [
    "ProjectedBoxes",
    "label_confidence",
    "occlusion_coverage",
    "occlusion_level",
    "project_landmarks",
    "shown_boxes",
    "suppress_duplicates",
    "truncation",
]


_HALF_UP = np.array([0.0, 0.5, 0.0])  # half a box's height up the camera y axis, per metre


class ProjectedBoxes:
    """Landmark boxes seen from one camera pose ``T_world_cam`` (arrays over M landmarks).

    Attributes:
        location_cam: (M, 3) bottom centres in the camera frame.
        rotation_y: (M,) headings.
        depth: (M,) depth of the box centre in front of camera 2, metres.
        boxes: (M, 4) 2D boxes clipped to the image (NaN where not visible).
        boxes_unclipped: (M, 4) 2D boxes before clipping to the image (None if not asked).
        visible: (M,) bool.
    """

    def __init__(
        self,
        camera: Camera,
        T_world_cam: np.ndarray,
        location_world: np.ndarray,
        R_world_obj: np.ndarray,
        dims: np.ndarray,
        min_depth: float = 0.5,
        unclipped: bool = True,
    ):
        # project_landmarks has shaped the arrays: no checks again per box.
        self.location_cam, self.rotation_y, raw, front = world_boxes_in_camera(
            camera, T_world_cam, location_world, R_world_obj, dims
        )
        centre = self.location_cam - _HALF_UP * dims[:, :1]
        self.depth = centre @ camera.P[2, :3] + camera.P[2, 3]
        self.boxes, valid = clip_boxes(camera, raw, front)
        self.boxes_unclipped = raw if unclipped else None
        self.visible = valid & (self.depth >= min_depth)


def project_landmarks(
    camera: Camera,
    T_world_cam: np.ndarray,
    location_world: np.ndarray,
    R_world_obj: np.ndarray,
    dims: np.ndarray,
    min_depth: float = 0.5,
    unclipped: bool = True,
) -> ProjectedBoxes:
    """Projects M world-frame boxes into the frame whose pose is ``T_world_cam`` (4, 4).

    Args:
        camera: camera 2 and image size.
        T_world_cam: (4, 4) the frame's pose (reference camera → world).
        location_world: (M, 3) bottom centres, world frame.
        R_world_obj: (M, 3, 3) object orientations, world frame.
        dims: (M, 3) (h, w, l) metres.
        min_depth: boxes whose centre is nearer than this (metres) are not visible.
        unclipped: also compute ``boxes_unclipped`` (needed for truncation only).
    """
    return ProjectedBoxes(
        camera,
        np.asarray(T_world_cam, dtype=np.float64),
        np.asarray(location_world, dtype=np.float64).reshape(-1, 3),
        np.asarray(R_world_obj, dtype=np.float64).reshape(-1, 3, 3),
        np.asarray(dims, dtype=np.float64).reshape(-1, 3),
        min_depth,
        unclipped,
    )


def shown_boxes(
    proj: ProjectedBoxes, vis: np.ndarray, hide_coverage: float, max_truncated: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(coverage, truncation, shown) of the visible landmarks ``vis`` of a projection: the
    fraction of each box covered by the nearer ones among them (:func:`occlusion_coverage`),
    its KITTI truncation (:func:`truncation`), and whether it is shown: covered less than
    ``hide_coverage`` and truncated at most ``max_truncated``."""
    if proj.boxes_unclipped is None:
        raise ValueError("proj: expected boxes_unclipped (project with unclipped=True), got None")
    boxes = proj.boxes[vis]
    coverage = occlusion_coverage(boxes, proj.depth[vis])
    trunc = truncation(boxes, proj.boxes_unclipped[vis])
    return coverage, trunc, (coverage < hide_coverage) & (trunc <= max_truncated)


def _area(boxes: np.ndarray) -> np.ndarray:
    return np.maximum(boxes[:, 2] - boxes[:, 0], 0) * np.maximum(boxes[:, 3] - boxes[:, 1], 0)


def truncation(boxes: np.ndarray, boxes_unclipped: np.ndarray) -> np.ndarray:
    """KITTI ``truncated``: (M,) fraction of each unclipped box outside the image, in [0, 1]."""
    full = _area(boxes_unclipped)
    with np.errstate(divide="ignore", invalid="ignore"):
        kept = np.where(full > 0, _area(boxes) / full, 0.0)
    return (1.0 - nan_to_zero(kept)).clip(0.0, 1.0)


def occlusion_coverage(boxes: np.ndarray, depths: np.ndarray, samples: int = 12) -> np.ndarray:
    """Fraction of each box covered by nearer boxes.

    Args:
        boxes: (M, 4) finite 2D boxes.
        depths: (M,) depths (smaller = nearer).
        samples: grid points per side sampled inside each box.

    Returns:
        (M,) coverage in [0, 1].
    """
    m = len(boxes)
    if m < 2:
        return np.zeros(m)
    gx, gy = _sample_grid(samples)
    x = boxes[:, 0:1] + gx * (boxes[:, 2:3] - boxes[:, 0:1])  # (M, S) sample points
    y = boxes[:, 1:2] + gy * (boxes[:, 3:4] - boxes[:, 1:2])
    nearer = depths[None, :] < depths[:, None]  # (M, M): box j is nearer than box i
    coverage = np.empty(m)
    # A block of boxes' samples against every nearer box at once, (B, S, M) booleans, the
    # block bounded so that a crowded frame stays within a few MB.
    block = max(1, _COVERAGE_CELLS // (len(gx) * m))
    for lo in range(0, m, block):
        sl = slice(lo, lo + block)
        inside = (
            (x[sl, :, None] >= boxes[None, None, :, 0])
            & (x[sl, :, None] <= boxes[None, None, :, 2])
            & (y[sl, :, None] >= boxes[None, None, :, 1])
            & (y[sl, :, None] <= boxes[None, None, :, 3])
            & nearer[sl, None, :]
        )
        coverage[sl] = inside.any(axis=2).mean(axis=1)
    return coverage


_COVERAGE_CELLS = 1 << 20  # booleans per block of occlusion_coverage's comparisons


def exact_coverage(boxes: np.ndarray, depths: np.ndarray, which: np.ndarray) -> np.ndarray:
    """Fraction of the area of each box ``which`` indexes that nearer boxes cover, exactly
    (the union of the nearer boxes within it, over the cells their edges cut it into; where
    :func:`occlusion_coverage`'s samples can miss a sliver and read 1).

    Args:
        boxes: (M, 4) finite 2D boxes.
        depths: (M,) depths (smaller = nearer).
        which: indices of the boxes to measure.

    Returns:
        (len(which),) coverage in [0, 1].
    """
    out = np.zeros(len(which))
    for n, i in enumerate(np.asarray(which, dtype=np.int64).tolist()):
        x0, y0, x1, y1 = (float(v) for v in boxes[i])
        area = (x1 - x0) * (y1 - y0)
        others = boxes[depths < depths[i]]
        if area <= 0 or not len(others):
            continue
        clipped = np.stack(
            [others[:, 0].clip(x0, x1), others[:, 1].clip(y0, y1),
             others[:, 2].clip(x0, x1), others[:, 3].clip(y0, y1)], axis=1,
        )  # fmt: skip
        clipped = clipped[(clipped[:, 2] > clipped[:, 0]) & (clipped[:, 3] > clipped[:, 1])]
        if not len(clipped):
            continue
        xs = np.unique(np.concatenate([[x0, x1], clipped[:, 0], clipped[:, 2]]))
        ys = np.unique(np.concatenate([[y0, y1], clipped[:, 1], clipped[:, 3]]))
        cx, cy = 0.5 * (xs[1:] + xs[:-1]), 0.5 * (ys[1:] + ys[:-1])
        inside = (
            (cx[:, None, None] > clipped[None, None, :, 0])
            & (cx[:, None, None] < clipped[None, None, :, 2])
            & (cy[None, :, None] > clipped[None, None, :, 1])
            & (cy[None, :, None] < clipped[None, None, :, 3])
        ).any(axis=2)
        cells = np.diff(xs)[:, None] * np.diff(ys)[None, :]
        out[n] = min(1.0, float((cells * inside).sum()) / area)
    return out


@functools.cache
def _sample_grid(samples: int) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) of a ``samples`` × ``samples`` grid of cell centres in the unit square, flat."""
    g = (np.arange(samples) + 0.5) / samples
    grid_x, grid_y = np.meshgrid(g, g)
    gx, gy = grid_x.ravel(), grid_y.ravel()
    gx.flags.writeable = gy.flags.writeable = False  # shared by every call
    return gx, gy


def occlusion_level(coverage: np.ndarray) -> np.ndarray:
    """KITTI ``occluded`` (M,) int from coverage: 0 (< 0.15), 1 (< 0.5), 2 otherwise."""
    coverage = np.asarray(coverage, dtype=np.float64)
    return np.where(coverage < 0.15, 0, np.where(coverage < 0.5, 1, 2)).astype(int)


def label_confidence(
    quality: np.ndarray | float,
    n_inliers: np.ndarray | float,
    agreement: np.ndarray | float,
    gap: np.ndarray | float,
    window: float,
) -> np.ndarray:
    """Label confidence in [0, 1] (see the module docstring for the formula).

    Args:
        quality: weighted mean detection score of the inlier observations, in [0, 1].
        n_inliers: inlier observation count.
        agreement: inlier fraction in [0, 1].
        gap: frames between the labelled frame and the nearest observation.
        window: the frame window (> 0).
    """
    # ndarray.clip is np.clip without its dispatch: the same arithmetic.
    quality = np.asarray(quality, dtype=np.float64).clip(0.0, 1.0)
    support = 1.0 - np.exp(-np.asarray(n_inliers, dtype=np.float64) / 3.0)
    agreement = np.asarray(agreement, dtype=np.float64).clip(0.0, 1.0)
    recency = 1.0 - 0.5 * (np.asarray(gap, dtype=np.float64) / max(window, 1e-9)).clip(0, 1)
    return (np.sqrt(quality) * support * np.sqrt(agreement) * recency).clip(0.0, 1.0)


def suppress_duplicates(
    boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.7
) -> np.ndarray:
    """Greedy NMS: (M,) bool mask of the boxes kept (highest score first)."""
    m = len(boxes)
    if m < 2:  # nothing to suppress
        return np.ones(m, dtype=bool)
    keep = np.zeros(m, dtype=bool)
    iou = iou_2d(boxes, boxes)
    suppressed = np.zeros(m, dtype=bool)
    for i in np.argsort(-np.asarray(scores), kind="stable"):
        if suppressed[i]:
            continue
        keep[i] = True
        suppressed |= iou[i] >= iou_threshold
    return keep
