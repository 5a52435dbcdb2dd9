"""Fusing one object's observations: position, orientation, dimensions, motion.

Every function here works on the observations of ONE landmark, in the world frame:

* Position: an information-weighted average. Monocular depth is uncertain along the viewing
  ray and much less across it, so observation ``i`` gets the 3×3 weight
  ``w_i (u uᵀ / σ_along² + (I − u uᵀ) / σ_perp²)`` (``u`` its unit ray). With one viewpoint
  this is the plain weighted average; as the camera moves past an object the rays fan out and
  the cross-ray precision of each view pins the depth of the others. Outliers (normalised
  residual above a threshold) are rejected and the average recomputed.
* Orientation: the weighted chordal L2 mean of rotation matrices (sum → SVD →
  ``U diag(1, 1, det(U Vᵀ)) Vᵀ``), after the 180° heading flips have been resolved: the
  object's length axis is found sign-free (principal axis of the weighted x-axis scatter),
  the weighted majority decides the heading along it, and minority observations are flipped
  by π about the object's own vertical axis (not averaged into a sideways car). Observations
  far off the axis (> ``axis_tolerance``) are rejected.
* Dimensions: weighted median per dimension.
* Motion: a constant-velocity fit with the same weights, and the test that decides whether
  the static model explains the observations (:mod:`mapping.map.motion`).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "chordal_mean",
    "fuse_position",
    "information_matrices",
    "normalised_residuals",
    "resolve_heading_flips",
    "weighted_median",
]


_EYE3 = np.eye(3)
_EYE3_TINY = 1e-12 * _EYE3
_FLIP_LAST = np.array([1.0, 1.0, -1.0])  # U · diag(1, 1, −1) as a column scaling
_TURN_Y = np.array([-1.0, 1.0, -1.0])  # rot_y(π) = diag(−1, 1, −1), as a column scaling


def chordal_mean(
    R: np.ndarray, weights: np.ndarray | None = None, validate: bool = True
) -> np.ndarray:
    """Weighted chordal L2 mean of rotations.

    Args:
        R: (N, 3, 3) rotation matrices, N ≥ 1.
        weights: (N,) non-negative weights (default: all 1), not all zero.
        validate: check shapes and weights (callers that guarantee them may skip it).

    Returns:
        (3, 3) the rotation closest (Frobenius) to ``Σ w_i R_i``.

    Raises:
        ValueError: on bad shapes, negative or all-zero weights.
    """
    if validate:
        R = np.asarray(R, dtype=np.float64)
        if R.ndim != 3 or R.shape[1:] != (3, 3) or R.shape[0] == 0:
            raise ValueError(f"R: expected shape (N, 3, 3) with N ≥ 1, got {R.shape}")
        weights = np.ones(len(R)) if weights is None else np.asarray(weights, dtype=np.float64)
        if weights.shape != (len(R),):
            raise ValueError(f"weights: expected shape ({len(R)},), got {weights.shape}")
        if np.any(weights < 0) or not np.all(np.isfinite(weights)):
            raise ValueError("weights: must be finite and non-negative")
        if weights.sum() <= 0:
            raise ValueError("weights: must not all be zero")
    M = (weights @ R.reshape(-1, 9)).reshape(3, 3)
    U, _, Vt = np.linalg.svd(M)
    Q = U @ Vt
    (a, b, c), (d, e, f), (g, h, i) = Q.tolist()
    if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0:  # det(Q)
        Q = (U * _FLIP_LAST) @ Vt
    return Q


def weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted median along axis 0.

    Args:
        values: (N,) or (N, D).
        weights: (N,) non-negative, not all zero.

    Returns:
        scalar array or (D,): the smallest value whose cumulative weight reaches half.
    """
    values = np.asarray(values, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    flat = values.reshape(len(values), -1)
    order = flat.argsort(axis=0)
    cum = w[order].cumsum(axis=0)
    idx = (cum >= 0.5 * cum[-1]).argmax(axis=0)
    columns = np.arange(flat.shape[1])
    return flat[order[idx, columns], columns].reshape(values.shape[1:])


def information_matrices(
    rays: np.ndarray, sigma_along: np.ndarray, sigma_perp: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """Per-observation 3×3 information matrices for ray-anisotropic position noise.

    Args:
        rays: (N, 3) unit viewing rays in the world frame.
        sigma_along: (N,) standard deviation along the ray, metres.
        sigma_perp: (N,) standard deviation across the ray, metres.
        weights: (N,) scalar weights multiplying each matrix.

    Returns:
        (N, 3, 3).
    """
    uu = rays[:, :, None] * rays[:, None, :]
    inv_a = 1.0 / np.square(sigma_along)
    inv_p = 1.0 / np.square(sigma_perp)
    info = uu * (inv_a - inv_p)[:, None, None] + _EYE3 * inv_p[:, None, None]
    return info * weights[:, None, None]


def _solve_weighted(info: np.ndarray, points: np.ndarray) -> np.ndarray:
    A = np.add.reduce(info, axis=0)
    b = np.einsum("nij,nj->i", info, points)
    return np.linalg.solve(A + _EYE3_TINY, b)


def fuse_position(
    points: np.ndarray,
    info: np.ndarray,
    info_unit: np.ndarray,
    reject: float = 3.0,
    iterations: int = 2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust information-weighted average of positions.

    Args:
        points: (N, 3) observed positions, world frame, metres; N ≥ 1.
        info: (N, 3, 3) weighted information matrices (fusion weights).
        info_unit: (N, 3, 3) unweighted information matrices (for the normalised residuals).
        reject: observations whose normalised residual ``sqrt(rᵀ Λ r)`` exceeds this are
            dropped (never below 2 observations kept, never the majority).
        iterations: rejection rounds.

    Returns:
        position (3,), inliers (N,) bool, residuals (N,) normalised residuals to the result.
    """
    inliers = np.ones(len(points), dtype=bool)
    p = _solve_weighted(info, points)
    for _ in range(iterations):
        res = normalised_residuals(points, p, info_unit)
        new = res <= reject
        if np.count_nonzero(new) < max(2, (len(points) + 1) // 2):
            # Too few survive: keep the best half instead of trusting the gate.
            new = res <= np.quantile(res, 0.5)
        if (new == inliers).all():  # np.array_equal of two (N,) masks
            return p, inliers, res  # the residuals to this p
        inliers = new
        p = _solve_weighted(info[inliers], points[inliers])
    return p, inliers, normalised_residuals(points, p, info_unit)


def normalised_residuals(points: np.ndarray, p: np.ndarray, info_unit: np.ndarray) -> np.ndarray:
    """(N,) ``sqrt(rᵀ Λ r)`` of each point's residual ``r`` to ``p``."""
    r = points - p
    return np.sqrt(np.einsum("ni,nij,nj->n", r, info_unit, r))


def resolve_heading_flips(
    R: np.ndarray, weights: np.ndarray, axis_tolerance: float = np.pi / 4
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resolves the 180° heading ambiguity of a set of object orientations.

    Args:
        R: (N, 3, 3) object-to-world rotations (object x = length axis).
        weights: (N,) non-negative weights.
        axis_tolerance: observations whose length axis is further than this (radians) from
            the consensus axis are marked as outliers.

    Returns:
        R_fixed (N, 3, 3) with minority headings turned by π about the object's y axis,
        flipped (N,) bool, inliers (N,) bool.
    """
    x_axes = R[:, :, 0]  # (N, 3) each object's length axis in the world
    scatter = (x_axes * weights[:, None]).T @ x_axes
    _, vecs = np.linalg.eigh(scatter)
    axis = vecs[:, -1]
    cosines = x_axes @ axis
    if weights @ np.sign(cosines) < 0:
        axis, cosines = -axis, -cosines
    flipped = cosines < 0
    R_fixed = R.copy()
    if flipped.any():
        R_fixed[flipped] = R[flipped] * _TURN_Y  # R · rot_y(π): columns x and z negated
    inliers = np.abs(cosines) >= math.cos(axis_tolerance)
    return R_fixed, flipped, inliers
