"""A landmark's fused estimate from its observations: one call, :func:`fuse`.

Static or moving (the motion test, :func:`mapping.map.motion.motion_test`), the position (the
information-weighted average with outliers rejected, or a moving car's track fit), the
orientation (the chordal mean after heading flips are resolved; a moving car heads where it
travels where its track says so precisely), the dimensions (weighted median) and the figures
the label policy reads (inliers, quality, best score, agreement). The landmark stores the
:class:`Estimate`; the primitives are :mod:`mapping.map.fusion` and :mod:`mapping.map.motion`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mapping.map import fusion, motion
from mapping.map.observations import OBS, ObservationNoise, Weights

__all__ = ["Estimate", "FusionSettings", "ego_travel", "fuse", "heading_from_track", "orientation"]


@dataclass(frozen=True)
class FusionSettings:
    """The values a landmark fuses its observations with, from the map's
    :class:`~mapping.map.config.MapConfig` (which documents each): its ``fusion`` group, the
    labels' ``min_observations`` and the ``motion`` group (``min_obs_motion`` is
    ``motion.min_observations``, ``motion_z`` is ``motion.z``, and so on).

    Attributes:
        noise: the observation noise model.
        outlier_threshold: normalised residual beyond which an observation is an outlier.
        axis_tolerance_deg: heading further off the consensus axis is an outlier.
        min_observations: inlier observations of a "static" (not "tentative") landmark.
        min_obs_motion: observations before the motion test runs.
        motion_min_displacement, motion_scale_tolerance, motion_z: the motion test's.
        moving_window: observed frames either side of a moving landmark's local fit.
        motion_heading: a moving landmark heads where it travels.
        motion_heading_sigma_deg, motion_heading_min_ratio: ... where the track gives the
            direction this precisely, for landmarks this much faster than the camera.
    """

    noise: ObservationNoise
    outlier_threshold: float
    axis_tolerance_deg: float
    min_observations: int
    min_obs_motion: int
    motion_min_displacement: float
    motion_scale_tolerance: float
    motion_z: float
    moving_window: int
    motion_heading: bool
    motion_heading_sigma_deg: float
    motion_heading_min_ratio: float


def _zeros() -> np.ndarray:
    return np.zeros(3)


@dataclass(frozen=True)
class Estimate:
    """A landmark's fused estimate (world frame).

    Attributes:
        status: "tentative" (too few inliers), "static" or "moving".
        location: (3,) bottom centre, metres (a moving landmark: its track fit at the fit's
            reference frame).
        R: (3, 3) orientation.
        dims: (3,) (h, w, l), metres.
        anchor: (3,) where the landmark is filed in the neighbour index (a moving one: where
            its track fit puts it at its last observation).
        velocity: (3,) metres per frame (zero unless moving).
        n_inliers: observations the fusion kept.
        quality: the inliers' weighted mean score.
        best_score: the inliers' highest score.
        agreement: n_inliers / observations.
        mean_depth: mean depth of the observations, metres.
        mean_frame: mean frame index of the observations.
        speed_bound: |v| + 2σ of the whole track's fit, metres per frame (inf: no fit).
        track: the whole track's constant-velocity fit (None: too few observations, or an
            estimate loaded from storage, which does not keep it).
    """

    status: str = "tentative"
    location: np.ndarray = field(default_factory=_zeros)
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    dims: np.ndarray = field(default_factory=lambda: np.array([1.5, 1.6, 3.9]))
    anchor: np.ndarray = field(default_factory=_zeros)
    velocity: np.ndarray = field(default_factory=_zeros)
    n_inliers: int = 0
    quality: float = 0.0
    best_score: float = 0.0
    agreement: float = 0.0
    mean_depth: float = 0.0
    mean_frame: float = 0.0
    speed_bound: float = math.inf
    track: motion.MotionFit | None = field(default=None, compare=False)


def orientation(R: np.ndarray, w: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """(chordal mean (3, 3), inlier mask) of (N, 3, 3) rotations weighted by ``w`` after their
    heading flips are resolved; every view counts where none is within ``tol`` radians."""
    R_fixed, _, inliers = fusion.resolve_heading_flips(R, w, tol)
    if not inliers.any() or w[inliers].sum() <= 0:
        inliers = np.ones(len(R), dtype=bool)
    # Weights here are ours (finite, non-negative, not all zero): no re-validation.
    return fusion.chordal_mean(R_fixed[inliers], w[inliers], validate=False), inliers


def ego_travel(obs: np.ndarray) -> tuple[float, float]:
    """(metres the camera moved, frames) from the first to the last observation of ``obs``."""
    frames = obs[:, OBS["frame"]]
    if len(frames) == 0:
        return 0.0, 0.0
    first, last = frames.argmin(), frames.argmax()
    step = obs[last, OBS["cam"]] - obs[first, OBS["cam"]]
    return math.sqrt(step @ step), float(frames[last] - frames[first])


def heading_from_track(
    R: np.ndarray,
    fit: motion.MotionFit | None,
    track: motion.MotionFit | None,
    travel: tuple[float, float],
    settings: FusionSettings,
) -> tuple[np.ndarray, bool]:
    """``R`` turned towards the direction of travel (:func:`motion.heading_from_motion`):
    from ``fit`` (a local fit, or None) where that settles it, else from ``track`` (the fit
    of the whole track), which is less local but, over many frames, far more precise.
    ``travel`` is the camera's (metres, frames) over the track (:func:`ego_travel`). The flag
    says whether the direction of travel set the heading; a turn by π alone leaves the axis
    the detector's reading, which it does not vouch for."""
    max_sigma = math.radians(settings.motion_heading_sigma_deg)
    # A parked car whose depth is consistently off by a factor (1 + s) seems to move at
    # s × the ego speed: slower apparent motion than the bound below says nothing about
    # its heading.
    ego, span = travel
    if span <= 0:
        return R, False
    min_speed = settings.motion_heading_min_ratio * ego / span
    if track is None or math.sqrt(track.velocity @ track.velocity) < min_speed:
        return R, False
    whole = (track.velocity, track.velocity_sigma, max_sigma)
    if fit is not None:
        turned, how = motion.heading_from_motion(R, fit.velocity, fit.velocity_sigma, max_sigma)
        if how == "track":
            return turned, True
        if how == "flipped":
            # The local fit's front/back stands; the whole track may give the direction.
            along, how = motion.heading_from_motion(turned, *whole)
            return (along, True) if how == "track" else (turned, False)
    turned, how = motion.heading_from_motion(R, *whole)
    return turned, how == "track"


def track_fit(obs: np.ndarray, weights: Weights) -> motion.MotionFit | None:
    """The constant-velocity fit of all of ``obs`` (None: too few)."""
    return motion.fit_constant_velocity(obs[:, OBS["loc"]], obs[:, OBS["frame"]], weights.info_unit)


def fuse(obs: np.ndarray, weights: Weights, settings: FusionSettings) -> Estimate:
    """The estimate of one landmark from its observation rows ``obs`` (N ≥ 1, N_COLUMNS) and
    their :func:`~mapping.map.observations.weights`."""
    c = settings
    n = len(obs)
    info, info_unit, w_pos, w_rot = weights
    R_all = obs[:, OBS["R"]].reshape(n, 3, 3)
    frames = obs[:, OBS["frame"]]
    tol = math.radians(c.axis_tolerance_deg)
    track = track_fit(obs, weights)
    speed_bound = math.inf
    if track is not None:
        v, sv = track.velocity, track.velocity_sigma
        speed_bound = math.sqrt(v @ v) + 2 * math.sqrt(sv @ sv)
    moving = False
    travel = ego_travel(obs)
    if n >= c.min_obs_motion:
        moving = motion.motion_test(
            track, travel[1], travel[0], c.motion_min_displacement, c.motion_scale_tolerance,
            c.motion_z,
        )  # fmt: skip
    if moving:
        assert track is not None
        status, velocity, location = "moving", track.velocity, track.position
        R, inliers = orientation(R_all, w_rot, tol)
        if c.motion_heading:  # ``track`` is the whole track's: no local fit to try first
            R, _ = heading_from_track(R, None, track, travel, c)
        anchor = track.at(float(frames.max()))
    else:
        status = "static" if n >= c.min_observations else "tentative"
        velocity = np.zeros(3)
        location, pos_in, _ = fusion.fuse_position(obs[:, OBS["loc"]], info, info_unit,
                                                   c.outlier_threshold)  # fmt: skip
        R, rot_in = orientation(R_all[pos_in], w_rot[pos_in], tol)
        inliers = pos_in.copy()
        inliers[np.flatnonzero(pos_in)[~rot_in]] = False
        anchor = location
    n_in = int(np.count_nonzero(inliers))
    w_in = w_pos[inliers] if n_in else w_pos
    dims = fusion.weighted_median(obs[inliers, OBS["dims"]] if n_in else obs[:, OBS["dims"]], w_in)
    scores = obs[:, OBS["score"]][inliers]
    # The sums and means below are the ufunc reductions that np.average, .max() and np.mean
    # run, called without their wrappers: the same arithmetic.
    return Estimate(
        status=status,
        location=location,
        R=R,
        dims=dims,
        anchor=anchor,
        velocity=velocity,
        n_inliers=n_in,
        quality=float(np.add.reduce(scores * w_in) / np.add.reduce(w_in)) if n_in else 0.0,
        best_score=float(np.maximum.reduce(scores)) if n_in else 0.0,
        agreement=n_in / n,
        mean_depth=float(np.add.reduce(np.abs(obs[:, OBS["depth"]])) / n),
        mean_frame=float(np.add.reduce(frames) / n),
        speed_bound=speed_bound,
        track=track,
    )
