"""Frame-to-map association: which detection is which landmark.

Three cues, combined into one cost matrix per frame and solved by one global assignment
(:func:`scipy.optimize.linear_sum_assignment`):

1. **2D IoU** between each landmark's 3D box projected through the frame's pose
   (:func:`mapping.geometry.boxes.project_boxes`) and the detection's 2D box.
2. **3D distance** in the world frame, normalised anisotropically: monocular depth error lies
   along the viewing ray and grows with distance, so the gate is ``gate_along(z)`` along the
   detection's ray and ``gate_perp(z)`` across it, both growing linearly with depth ``z``.
   A normalised distance of 1 is the edge of the gate.
3. **ORB descriptors** (Hamming distance) of the detection's image crop against a bounded bank
   of descriptors the landmark has collected, when images are given.

A pair is admissible when it is inside the 3D gate, or when the IoU is high and it is inside
twice the gate (the 2D cue is reliable where depth is not), or when the descriptors match well
and it is inside twice the gate. Inadmissible pairs get a prohibitive cost; assigned pairs
above ``max_cost`` are discarded.

Only landmarks near the camera take part (:mod:`mapping.map.landmark_index`), so the cost of
a frame does not depend on how many landmarks are elsewhere in the map.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = [
    "AssociationWeights",
    "assign",
    "association_costs",
    "descriptor_similarity",
    "normalised_distances",
    "orb_descriptors",
    "pointwise_normalised_distances",
]

_INFEASIBLE = 1e6
ORB_CROP_SIZE = 64  # px: shorter side of the crops ORB describes (see orb_descriptors)


def normalised_distances(
    det_points: np.ndarray,
    cam_center: np.ndarray,
    landmark_points: np.ndarray,
    gate_along: np.ndarray,
    gate_perp: np.ndarray,
) -> np.ndarray:
    """Ray-anisotropic distances between detections and landmarks.

    Args:
        det_points: (N, 3) detection positions, world frame, metres.
        cam_center: (3,) camera-2 centre in the world frame.
        landmark_points: (M, 3) landmark positions (predicted for this frame), world frame.
        gate_along: (N,) gate along each detection's viewing ray, metres.
        gate_perp: (N,) gate across it, metres.

    Returns:
        (N, M) ``sqrt((d_along / gate_along)² + (d_perp / gate_perp)²)``.
    """
    rays = det_points - cam_center
    rays = rays / np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-9)
    delta = landmark_points[None, :, :] - det_points[:, None, :]  # (N, M, 3)
    along = np.einsum("nmi,ni->nm", delta, rays)
    perp_sq = np.maximum(np.einsum("nmi,nmi->nm", delta, delta) - along**2, 0.0)
    return np.sqrt((along / gate_along[:, None]) ** 2 + perp_sq / gate_perp[:, None] ** 2)


def pointwise_normalised_distances(
    det_points: np.ndarray,
    cam_centers: np.ndarray,
    landmark_point: np.ndarray,
    gate_along: np.ndarray,
    gate_perp: np.ndarray,
) -> np.ndarray:
    """Ray-anisotropic distances of N observations (each with its own camera) to one point.

    Args:
        det_points: (N, 3) observed positions, world frame, metres.
        cam_centers: (N, 3) camera-2 centre of each observation, world frame.
        landmark_point: (3,) the landmark position.
        gate_along, gate_perp: (N,) gates as in :func:`normalised_distances`.

    Returns:
        (N,) normalised distances (1 = edge of the gate).
    """
    rays = det_points - cam_centers
    rays = rays / np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-9)
    delta = np.asarray(landmark_point, dtype=np.float64)[None, :] - det_points
    along = np.einsum("ni,ni->n", delta, rays)
    perp_sq = np.clip(np.einsum("ni,ni->n", delta, delta) - along**2, 0.0, None)
    return np.sqrt((along / gate_along) ** 2 + perp_sq / gate_perp**2)


def orb_descriptors(
    image: np.ndarray, bbox: Iterable[float], max_features: int = 32, min_size: int = 16
) -> np.ndarray:
    """ORB descriptors of an image crop.

    Args:
        image: (H, W, 3) uint8 BGR or (H, W) uint8 gray.
        bbox: (x1, y1, x2, y2) pixels.
        max_features: keypoints kept (strongest first).
        min_size: crops whose shorter side is below this (pixels) give no descriptors. Every
            other crop is rescaled to a shorter side of :data:`ORB_CROP_SIZE` px — small ones
            up so ORB's patches fit, large (near) ones down — so the cost per crop is bounded
            and an object is described at about the same scale at any distance.

    Returns:
        (K, 32) uint8, K ≤ max_features (K = 0 for empty or featureless crops).
    """
    h, w = image.shape[:2]
    x1, y1, x2, y2 = (float(v) for v in bbox)
    xa, ya = max(0, math.floor(x1)), max(0, math.floor(y1))
    xb, yb = min(w, math.ceil(x2)), min(h, math.ceil(y2))
    if xb - xa < min_size or yb - ya < min_size:
        return np.zeros((0, 32), dtype=np.uint8)
    crop = image[ya:yb, xa:xb]
    if crop.ndim == 3:
        crop = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY)
    crop = np.ascontiguousarray(crop, dtype=np.uint8)
    short = min(crop.shape)
    if short != ORB_CROP_SIZE:
        scale = ORB_CROP_SIZE / short
        interpolation = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
        crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=interpolation)
    orb = cv2.ORB.create(nfeatures=max_features, edgeThreshold=8, patchSize=15, fastThreshold=10)
    _, desc = orb.detectAndCompute(crop, None)
    if desc is None:
        return np.zeros((0, 32), dtype=np.uint8)
    return desc[:max_features]


def descriptor_similarity(
    query: np.ndarray, bank: np.ndarray, max_hamming: int = 40, ratio: float = 0.85
) -> float:
    """Fraction of ``query`` descriptors with a good match in ``bank``.

    Args:
        query: (K, 32) uint8.
        bank: (L, 32) uint8.
        max_hamming: largest Hamming distance (of 256 bits) that counts as a match.
        ratio: Lowe's ratio test between the best and second-best distance.

    Returns:
        A similarity in [0, 1]; NaN when either side is empty (no evidence).
    """
    if len(query) == 0 or len(bank) == 0:
        return float("nan")
    bits = np.unpackbits(query[:, None, :] ^ bank[None, :, :], axis=2)
    dist = bits.sum(axis=2)  # (K, L)
    if dist.shape[1] >= 2:
        two = np.partition(dist, 1, axis=1)[:, :2]
        good = (two[:, 0] <= max_hamming) & (two[:, 0] < ratio * two[:, 1])
    else:
        good = dist[:, 0] <= max_hamming
    return float(np.mean(good))


def descriptor_similarity_matrix(
    queries: list[np.ndarray],
    banks: list[np.ndarray],
    max_hamming: int = 40,
    ratio: float = 0.85,
) -> np.ndarray:
    """:func:`descriptor_similarity` of every (query, bank) pair at once.

    The two smallest Hamming distances of every query descriptor to one bank come from one
    ``cv2.batchDistance`` call (NORM_HAMMING, K=2; it releases the GIL), so the loop runs over
    banks, not pairs. The result equals the pairwise function exactly (integer distances, the
    same tests).

    Args:
        queries: N arrays (K_i, 32) uint8 (a detection's descriptors; K_i may be 0).
        banks: M arrays (L_j, 32) uint8 (a landmark's descriptors; L_j may be 0).

    Returns:
        (N, M) similarities in [0, 1]; NaN where either side is empty.
    """
    n, m = len(queries), len(banks)
    out = np.full((n, m), np.nan)
    q_sizes = np.array([len(q) for q in queries], dtype=np.int64)
    if n == 0 or m == 0 or q_sizes.sum() == 0:
        return out
    Q = np.ascontiguousarray(np.concatenate([q for q in queries if len(q)]), dtype=np.uint8)
    nonempty = q_sizes > 0
    starts = np.concatenate([[0], np.cumsum(q_sizes[nonempty])])[:-1]
    for j, bank in enumerate(banks):
        if len(bank) == 0:
            continue
        B = np.ascontiguousarray(bank, dtype=np.uint8)
        k = 2 if len(B) >= 2 else 1
        dist, _ = cv2.batchDistance(Q, B, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=k)
        if k == 2:  # the nearest and second-nearest distances, ascending
            good = (dist[:, 0] <= max_hamming) & (dist[:, 0] < ratio * dist[:, 1])
        else:
            good = dist[:, 0] <= max_hamming
        out[nonempty, j] = np.add.reduceat(good.astype(np.float64), starts) / q_sizes[nonempty]
    return out


RESCUE_REACH = 2.0
"""Normalised 3D distance beyond which no evidence admits a pair (:func:`association_costs`):
a pair farther than this is infeasible whatever its IoU or descriptor similarity, so the
similarity of such a pair need not be computed."""


@dataclass(frozen=True)
class AssociationWeights:
    """Weights and gates of the association cost (see the module docstring)."""

    iou: float = 1.0  # weight of (1 − IoU)
    distance: float = 1.0  # weight of the normalised 3D distance (clipped at 2)
    descriptor: float = 0.5  # weight of (1 − descriptor similarity) when both have descriptors
    iou_min: float = 0.1  # a visible landmark needs at least this IoU with the detection
    iou_rescue: float = 0.5  # IoU that admits a pair out to twice the 3D gate
    descriptor_rescue: float = 0.3  # similarity that admits a pair out to twice the 3D gate
    max_cost: float = 1.3  # assigned pairs costing more are rejected


def association_costs(
    iou: np.ndarray,
    distance: np.ndarray,
    similarity: np.ndarray | None,
    weights: AssociationWeights,
) -> np.ndarray:
    """The (N, M) cost matrix of N detections vs M landmarks.

    Args:
        iou: (N, M) IoU of detection boxes and projected landmark boxes; NaN where the
            landmark does not project into the image (no 2D evidence: the IoU term is 0.5).
        distance: (N, M) normalised 3D distances (:func:`normalised_distances`).
        similarity: (N, M) descriptor similarities, NaN where unknown; or None.
        weights: cost weights and gates.

    Returns:
        (N, M) costs; inadmissible pairs cost 1e6.
    """
    seen = np.isfinite(iou)
    iou = np.where(seen, iou, 0.0)
    cost = weights.iou * np.where(seen, 1.0 - iou, 0.5) + weights.distance * np.minimum(
        distance, RESCUE_REACH
    )
    admissible = (distance <= 1.0) | ((iou >= weights.iou_rescue) & (distance <= RESCUE_REACH))
    admissible &= ~seen | (iou >= weights.iou_min)
    if similarity is not None:
        known = np.isfinite(similarity)
        sim = np.where(known, similarity, 0.0)
        cost = cost + np.where(known, weights.descriptor * (1.0 - sim), 0.0)
        admissible |= known & (sim >= weights.descriptor_rescue) & (distance <= RESCUE_REACH)
    return np.where(admissible, cost, _INFEASIBLE)


def assign(cost: np.ndarray, max_cost: float) -> list[tuple[int, int]]:
    """One global assignment; returns (row, column) pairs costing at most ``max_cost``."""
    if cost.size == 0:
        return []
    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if cost[r, c] <= max_cost]
