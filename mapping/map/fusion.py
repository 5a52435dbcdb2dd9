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
  the static model explains the observations (see :func:`motion_test`). Where that fit
  gives the direction of travel precisely, it is the heading of a moving car
  (:func:`heading_from_motion`): cars drive forwards, and the direction of a track over
  several frames is a far better heading than appearance, which confuses front and back.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "MotionFit",
    "chordal_mean",
    "depth_scale_from_parallax",
    "fit_constant_velocity",
    "fuse_position",
    "heading_from_motion",
    "information_matrices",
    "motion_test",
    "normalised_residuals",
    "resolve_heading_flips",
    "weighted_median",
]


_EYE3 = np.eye(3)
_EYE3_TINY = 1e-12 * _EYE3
_FLIP_LAST = np.array([1.0, 1.0, -1.0])  # U · diag(1, 1, −1) as a column scaling
_EYE6_TINY = 1e-9 * np.eye(6)
_V_DIAG = np.array([3, 4, 5])  # the velocity block's diagonal in the 6×6 covariance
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
    order = np.argsort(flat, axis=0)
    cum = np.cumsum(w[order], axis=0)
    idx = np.argmax(cum >= 0.5 * cum[-1], axis=0)
    result = flat[order[idx, np.arange(flat.shape[1])], np.arange(flat.shape[1])]
    return result.reshape(values.shape[1:])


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
    A = info.sum(axis=0)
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
        if new.sum() < max(2, (len(points) + 1) // 2):
            # Too few survive: keep the best half instead of trusting the gate.
            new = res <= np.quantile(res, 0.5)
        if np.array_equal(new, inliers):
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


@dataclass(frozen=True)
class MotionFit:
    """Constant-velocity fit ``p(t) = position + velocity (t − t_ref)``.

    Attributes:
        position: (3,) metres at ``t_ref``.
        velocity: (3,) metres per frame.
        t_ref: reference frame index (weighted mean of the fitted frames).
        velocity_sigma: (3,) standard deviation of the velocity, scaled by the empirical
            residual level when that exceeds the model's.
        chi2_moving: Σ rᵀΛr of the constant-velocity model.
    """

    position: np.ndarray
    velocity: np.ndarray
    t_ref: float
    velocity_sigma: np.ndarray
    chi2_moving: float

    def at(self, t: float | np.ndarray) -> np.ndarray:
        """Predicted positions (…, 3) at frame(s) ``t``."""
        dt = np.asarray(t, dtype=np.float64) - self.t_ref
        return self.position + dt[..., None] * self.velocity


def fit_constant_velocity(
    points: np.ndarray, times: np.ndarray, info: np.ndarray
) -> MotionFit | None:
    """Weighted least-squares constant-velocity fit.

    Args:
        points: (N, 3) positions, world frame.
        times: (N,) frame indices.
        info: (N, 3, 3) information matrices (their scale sets the residual normalisation).

    Returns:
        The fit, or None when fewer than 3 observations or fewer than 2 distinct frames.
    """
    if len(points) < 3 or times.max() <= times.min():
        return None
    n = len(points)
    info9 = info.reshape(n, 9)
    trace = info9[:, 0] + info9[:, 4] + info9[:, 8]
    t_ref = float(trace @ times / trace.sum())
    dt = times - t_ref
    # Normal equations for x = (p, v): A = Σ [Λ, dtΛ; dtΛ, dt²Λ], b = Σ [Λp; dtΛp].
    powers = np.empty((3, n))
    powers[0], powers[1], powers[2] = 1.0, dt, dt * dt
    m = (powers @ info9).reshape(3, 3, 3)
    A = np.empty((6, 6))
    A[:3, :3], A[3:, 3:] = m[0], m[2]
    A[:3, 3:] = A[3:, :3] = m[1]
    Lp = (info @ points[:, :, None])[:, :, 0]
    b = (powers[:2] @ Lp).ravel()
    try:
        cov = np.linalg.inv(A + _EYE6_TINY)
    except np.linalg.LinAlgError:
        return None
    x = cov @ b
    p0, v = x[:3], x[3:]
    r_mov = points - (p0 + dt[:, None] * v)
    chi2_moving = float(np.einsum("ni,nij,nj->", r_mov, info, r_mov))
    dof = max(3 * len(points) - 6, 1)
    scale = max(1.0, chi2_moving / dof)
    v_sigma = np.sqrt(np.maximum(cov[_V_DIAG, _V_DIAG] * scale, 0.0))
    return MotionFit(p0, v, t_ref, v_sigma, chi2_moving)


def depth_scale_from_parallax(
    tracks: Iterable[tuple[np.ndarray, np.ndarray]], min_travel: float
) -> tuple[float, int]:
    """The detector's depth scale, from static objects seen while the camera moved.

    A detector whose depths are off by a factor s places a static object at
    ``p_i = c_i + s (X − c_i)`` from camera centre ``c_i``. With ``v_i = p_i − c_i``, the
    deviations from the track means obey ``v_i − v̄ = −s (c_i − c̄)``: regressing the
    detections on the camera's own travel, which the poses give exactly, measures s without
    any noise in the regressor (so without attenuation). Each object gives a slope; the result
    is their median weighted by the travel energy ``Σ‖c_i − c̄‖²``.

    Args:
        tracks: (camera centres (N, 3), detected positions (N, 3)) per static object, world
            frame, metres.
        min_travel: metres: objects whose RMS camera travel is shorter give no slope.

    Returns:
        (s, number of objects that gave a slope); (1.0, 0) without any.
    """
    slopes, energy = [], []
    for cams, points in tracks:
        a = cams - cams.mean(axis=0)
        v = points - cams
        b = v - v.mean(axis=0)
        e = float(np.einsum("ij,ij->", a, a))
        if len(cams) < 2 or e < min_travel**2 * len(cams):
            continue
        slopes.append(-float(np.einsum("ij,ij->", a, b)) / e)
        energy.append(e)
    if not slopes:
        return 1.0, 0
    return float(weighted_median(np.array(slopes), np.array(energy))), len(slopes)


def motion_test(
    fit: MotionFit | None,
    span_frames: float,
    ego_displacement: float,
    min_displacement: float,
    scale_tolerance: float,
    z_threshold: float = 3.0,
) -> bool:
    """Whether the observations need a moving object to explain them.

    The apparent displacement over the observed span, ``|v| · span``, must exceed all of:
    ``min_displacement`` metres; what a depth scale error of ``scale_tolerance`` would fake
    while the camera moves ``ego_displacement`` metres (a detector that is consistently 10 %
    short makes a parked car seem to drift along with the ego motion); and ``z_threshold``
    standard deviations of the fitted displacement.

    Args:
        fit: from :func:`fit_constant_velocity` (None → not moving).
        span_frames: last − first observed frame.
        ego_displacement: camera travel between those frames, metres.
        min_displacement: metres.
        scale_tolerance: relative depth scale error the static model tolerates.
        z_threshold: significance in standard deviations.
    """
    if fit is None or span_frames <= 0:
        return False
    speed = float(np.linalg.norm(fit.velocity))
    displacement = speed * span_frames
    if speed > 0:
        sigma_speed = float(np.linalg.norm(fit.velocity * fit.velocity_sigma) / speed)
    else:
        sigma_speed = float(np.linalg.norm(fit.velocity_sigma))
    limit = max(
        min_displacement,
        scale_tolerance * ego_displacement,
        z_threshold * sigma_speed * span_frames,
    )
    return displacement > limit


def heading_from_motion(
    R: np.ndarray,
    velocity: np.ndarray,
    velocity_sigma: np.ndarray,
    max_sigma: float,
    min_z: float = 2.0,
) -> tuple[np.ndarray, str]:
    """Turns a moving object's orientation towards its direction of travel.

    The velocity is projected onto the object's ground plane (normal: its y axis, which
    stays). Cars drive forwards, so:

    * where the direction of travel is precise — angular uncertainty ``|σ_v| / |v|``
      (small-angle) at most ``max_sigma`` — the length axis (x, forwards) is put along it;
    * else, where the velocity along the current length axis is significant (``min_z`` σ)
      and negative, the heading is turned by π (a front/back confusion of appearance);
    * else the orientation stays. Objects that reverse are the exception this accepts.

    Args:
        R: (3, 3) object-to-world rotation (object x = length axis, y = down).
        velocity: (3,) world-frame velocity (any unit of time).
        velocity_sigma: (3,) its standard deviation per axis (same unit).
        max_sigma: radians.
        min_z: significance of the velocity along the length axis for a turn by π.

    Returns:
        (the orientation, "track" | "flipped" | "kept").
    """
    up = R[:, 1]
    v = velocity - (velocity @ up) * up
    speed = float(np.sqrt(v @ v))
    if speed > 0 and float(np.sqrt(velocity_sigma @ velocity_sigma)) <= max_sigma * speed:
        x = v / speed
        # The columns x, up and x × up (np.cross's arithmetic, without its generic dispatch).
        (a0, a1, a2), (b0, b1, b2) = x.tolist(), up.tolist()
        z = np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
        return np.array([x, up, z]).T.copy(), "track"
    x = R[:, 0]
    along = float(v @ x)
    sigma_along = float(np.sqrt(np.sum((velocity_sigma * x) ** 2)))
    if along < 0 and -along >= min_z * sigma_along:
        return R * _TURN_Y, "flipped"
    return R, "kept"
