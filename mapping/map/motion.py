"""A landmark's motion from its observations: the constant-velocity fit, the test of whether
the static model explains them, the heading a moving car's track gives it, and the depth
scale its parallax against the camera's travel gives.

The fit uses the same information weights as the fused position (:mod:`mapping.map.fusion`).
Where it gives the direction of travel precisely, it is the heading of a moving car
(:func:`heading_from_motion`): cars drive forwards, and the direction of a track over several
frames is a far better heading than appearance, which confuses front and back.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from mapping.map.fusion import weighted_median

__all__ = [
    "MotionFit",
    "depth_scale_from_parallax",
    "fit_constant_velocity",
    "heading_from_motion",
    "motion_test",
]

_EYE6_TINY = 1e-9 * np.eye(6)
_V_DIAG = np.array([3, 4, 5])  # the velocity block's diagonal in the 6×6 covariance
_TURN_Y = np.array([-1.0, 1.0, -1.0])  # rot_y(π) = diag(−1, 1, −1), as a column scaling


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
    if len(points) < 3 or np.maximum.reduce(times) <= np.minimum.reduce(times):
        return None
    n = len(points)
    info9 = info.reshape(n, 9)
    trace = info9[:, 0] + info9[:, 4] + info9[:, 8]
    t_ref = float(trace @ times / np.add.reduce(trace))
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
    speed = _norm(fit.velocity)
    displacement = speed * span_frames
    if speed > 0:
        sigma_speed = _norm(fit.velocity * fit.velocity_sigma) / speed
    else:
        sigma_speed = _norm(fit.velocity_sigma)
    limit = max(
        min_displacement,
        scale_tolerance * ego_displacement,
        z_threshold * sigma_speed * span_frames,
    )
    return displacement > limit


def _norm(v: np.ndarray) -> float:
    """np.linalg.norm of a 1-D float64 array, as it computes it (sqrt of ``v.dot(v)``)."""
    return math.sqrt(v.dot(v))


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
