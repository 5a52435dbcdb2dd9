"""The road's direction as a prior for parked cars' headings (opt-in: ``road_heading_prior``).

A parked car's heading read from appearance is the detector's own reading, with its per-car
errors, so by default the map vouches for no parked car's heading (:mod:`mapping.labels.labeling`).
Most parked cars, though, line up with the road: along the kerb, or across it in bays (as
measured on KITTI tracking: ``bench/RESULTS.md``). The poses give that direction: the camera's
travel over the frames around the one where it saw the car nearest (:func:`travel_yaw`). The
car's fused appearance heading then says which of the four road directions it faces (along,
against, across either way: the nearest), or that it faces none of them (an angled bay, a lot,
a car left askew).

Which it is, is calibrated on the drive itself, not by a fixed tolerance. Each static
landmark's deviation ``d`` ∈ [0°, 45°] from its nearest road direction is taken as a draw of
a two-part mixture (:func:`fit_alignment`): cars that line up with the road, whose deviation
is the detector's heading error plus the car's own (half-normal with scale σ, truncated to
45°), and the others (uniform on [0°, 45°]). EM over the drive's static landmarks gives σ,
the aligned share and each landmark's posterior of being aligned. A landmark whose posterior
reaches ``road_heading_posterior`` labels with the road direction, and its heading is vouched
for; the others keep their appearance heading, unvouched. With fewer than
``road_heading_landmarks`` static landmarks that have a direction of travel, the map has too
little to calibrate on and the prior stays off for the drive.

A detector with small heading errors gives a narrow σ, so only cars that truly line up are
taken; one with large per-car errors widens σ, and fewer angled cars stay apart from the
aligned ones (the posterior says so). The front/back reading stays the detector's (its fused
reading over the views): the road says which axis, not which end. So the prior vouches only
for a car whose views agree on that end (:func:`front_back_share` ≥
``road_heading_front_back``): a detector that reads cars front to back in some views but not
in others (as the self-training study's source model does on the target drives) then leaves
those cars unvouched, rather than teaching the network their majority reading.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from mapping.geometry.transforms import rot_y, wrap_angle, yaw_from_rotation
from mapping.map.landmark import Landmark
from mapping.map.observations import OBS
from mapping.map.state import FrameLog

__all__ = [
    "RoadHeadings",
    "fit_alignment",
    "front_back_share",
    "road_headings",
    "snap_to_road",
    "travel_direction",
    "travel_yaw",
]

TRAVEL_HALF_WINDOW = 10  # frames either side of the nearest view over which the travel counts
MIN_TRAVEL_M = 2.0  # metres the camera must travel there for a direction (else: it stood)
_QUARTER = math.pi / 2
_HALF_RANGE = math.pi / 4  # deviations from the nearest road direction lie in [0, 45°]
_SIGMA_FLOOR = math.radians(0.5)
_EM_ITERATIONS = 100


@dataclass(frozen=True)
class RoadHeadings:
    """The prior on one drive: the snapped headings and the calibration behind them.

    Attributes:
        rotations: landmark id → (3, 3) R_world_obj along its road direction, for the static
            landmarks taken as aligned with the road.
        sigma_deg: the aligned cars' deviation scale on this drive (nan: not calibrated).
        aligned_share: the mixture's share of aligned cars (nan: not calibrated).
        count: static landmarks with a direction of travel (what the fit saw).
        aligned: the ids of the static landmarks whose posterior of lining up with the road
            reaches the threshold, whatever their views say of the front
            (:mod:`mapping.labels.confirmation`'s road confirmation asks for the axis only).
        seen: the ids of the static landmarks with a direction of travel (``count`` of them).
        min_posterior: the posterior ``aligned`` asks for.
    """

    rotations: dict[int, np.ndarray] = field(default_factory=dict)
    sigma_deg: float = math.nan
    aligned_share: float = math.nan
    count: int = 0
    aligned: frozenset[int] = frozenset()
    seen: frozenset[int] = frozenset()
    min_posterior: float = math.nan

    def clutter_share(self) -> float:
        """The share of landmarks of random heading (uniform deviation on [0°, 45°]) that the
        fit takes as aligned: the deviations whose posterior reaches ``min_posterior`` are
        those below one bound, found in closed form (nan: not calibrated)."""
        sigma, share, p = math.radians(self.sigma_deg), self.aligned_share, self.min_posterior
        if math.isnan(sigma) or math.isnan(share) or math.isnan(p):
            return math.nan
        if p <= 0.0:
            return 1.0
        if p >= 1.0:
            return 0.0
        norm = math.sqrt(2.0 / math.pi) / sigma / math.erf(_HALF_RANGE / (sigma * math.sqrt(2)))
        ratio = p * (1.0 - share) / (_HALF_RANGE * (1.0 - p) * share * norm)
        if ratio >= 1.0:
            return 0.0
        return min(sigma * math.sqrt(-2.0 * math.log(ratio)), _HALF_RANGE) / _HALF_RANGE

    def summary(self) -> dict:
        """JSON-ready figures of the calibration."""
        return {
            "landmarks": self.count,
            "aligned": len(self.rotations),
            "sigma_deg": None if math.isnan(self.sigma_deg) else round(self.sigma_deg, 3),
            "aligned_share": None
            if math.isnan(self.aligned_share)
            else round(self.aligned_share, 4),
        }


def travel_yaw(lm: Landmark, frames: FrameLog) -> float | None:
    """Yaw (about the world y axis, as :func:`mapping.geometry.transforms.yaw_from_rotation`) of the
    camera's travel over the added frames within :data:`TRAVEL_HALF_WINDOW` of the landmark's
    nearest view (its observation of least depth); None where the camera moved less than
    :data:`MIN_TRAVEL_M` there."""
    if lm.n_obs == 0:
        return None
    nearest = int(lm.obs[np.argmin(np.abs(lm.obs[:, OBS["depth"]])), OBS["frame"]])
    span = frames.span_between(nearest - TRAVEL_HALF_WINDOW, nearest + TRAVEL_HALF_WINDOW)
    if span is None:
        return None
    return travel_direction(frames.T_world_cam(span[0]), frames.T_world_cam(span[1]))


def travel_direction(T_from: np.ndarray, T_to: np.ndarray) -> float | None:
    """Yaw of the camera's displacement from pose ``T_from`` to pose ``T_to`` (4×4
    ``T_world_cam``) on the ground plane; None where it is shorter than :data:`MIN_TRAVEL_M`
    (the camera stood)."""
    step = T_to[:3, 3] - T_from[:3, 3]
    if math.hypot(step[0], step[2]) < MIN_TRAVEL_M:
        return None
    return math.atan2(-step[2], step[0])


def front_back_share(lm: Landmark) -> float:
    """The score-weighted share of the landmark's observations along its fused length axis
    (within 45° of it either way) that point the fused way rather than the opposite one
    (1.0: every view reads the same end as the front; nan: no observation along the axis)."""
    x_axes = lm.obs[:, OBS["R"]].reshape(-1, 3, 3)[:, :, 0]
    cosines = x_axes @ lm.R[:, 0]
    along = np.abs(cosines) >= math.cos(_HALF_RANGE)
    weights = lm.obs[along, OBS["score"]]
    if weights.sum() <= 0:
        return math.nan
    return float(weights[cosines[along] > 0].sum() / weights.sum())


def snap_to_road(yaw: float, road_yaw: float) -> tuple[float, float]:
    """(the road direction nearest ``yaw`` — along, against or across ``road_yaw`` —, the
    absolute deviation from it, radians in [0, π/4])."""
    k = round(float(wrap_angle(yaw - road_yaw)) / _QUARTER)
    snapped = float(wrap_angle(road_yaw + k * _QUARTER))
    return snapped, abs(float(wrap_angle(yaw - snapped)))


def fit_alignment(deviations: np.ndarray) -> tuple[float, float, np.ndarray]:
    """EM for the two-part mixture of the module docstring.

    Args:
        deviations: (N,) radians in [0, π/4], N ≥ 1.

    Returns:
        (σ radians, aligned share, (N,) posterior of each being aligned).
    """
    d = np.asarray(deviations, dtype=np.float64)
    sigma, share = math.radians(10.0), 0.5
    uniform = 1.0 / _HALF_RANGE
    post = np.full(d.shape, share)
    for _ in range(_EM_ITERATIONS):
        # Half-normal truncated to [0, π/4]: its mass there is erf(π/4 / (σ√2)).
        norm = math.sqrt(2.0 / math.pi) / sigma / math.erf(_HALF_RANGE / (sigma * math.sqrt(2)))
        aligned = share * norm * np.exp(-0.5 * (d / sigma) ** 2)
        new = aligned / (aligned + (1.0 - share) * uniform)
        share = float(np.clip(new.mean(), 1e-3, 1.0 - 1e-3))
        weight = float(new.sum())
        if weight <= 0:
            break
        sigma = max(math.sqrt(float(new @ d**2) / weight), _SIGMA_FLOOR)
        converged = np.max(np.abs(new - post)) < 1e-6
        post = new
        if converged:
            break
    return sigma, share, post


def road_headings(
    landmarks: Iterable[Landmark],
    frames: FrameLog,
    min_observations: int,
    min_landmarks: int,
    min_posterior: float,
    min_front_back: float = 0.0,
) -> RoadHeadings:
    """The prior over a map's static landmarks (see the module docstring).

    Args:
        landmarks: every landmark of the map.
        frames: the map's frames (their poses give the direction of travel).
        min_observations: inlier observations a static landmark needs to take part.
        min_landmarks: static landmarks with a direction of travel needed to calibrate.
        min_posterior: the posterior of being aligned a landmark needs to be snapped.
        min_front_back: the :func:`front_back_share` a snapped landmark needs to be vouched
            for (fewer: it takes part in the calibration but keeps its appearance heading).
    """
    ids, yaws, roads, ends = [], [], [], []
    for lm in landmarks:
        if lm.status != "static" or lm.n_inliers < min_observations:
            continue
        road = travel_yaw(lm, frames)
        if road is not None:
            ids.append(lm.id)
            yaws.append(float(yaw_from_rotation(lm.R)))
            roads.append(road)
            ends.append(front_back_share(lm))
    if len(ids) < max(min_landmarks, 1):
        return RoadHeadings(count=len(ids))
    snapped, deviation = np.array([snap_to_road(y, r) for y, r in zip(yaws, roads, strict=True)]).T
    sigma, share, post = fit_alignment(deviation)
    rotations = {
        lid: rot_y(float(s))
        for lid, s, p, end in zip(ids, snapped, post, ends, strict=True)
        if p >= min_posterior and end >= min_front_back
    }  # fmt: skip
    aligned = frozenset(lid for lid, p in zip(ids, post, strict=True) if p >= min_posterior)
    return RoadHeadings(
        rotations, math.degrees(sigma), share, len(ids), aligned, frozenset(ids), min_posterior
    )
