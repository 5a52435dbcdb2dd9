"""The road's direction as a prior for parked cars' headings (opt-in: ``road_heading_prior``).

A parked car's heading read from appearance is the detector's own reading, with its per-car
errors, so by default the map vouches for no parked car's heading (:mod:`mapping.labels.labeling`).
Most parked cars, though, line up with the road: along the kerb, or across it in bays (as
measured on KITTI tracking: ``bench/RESULTS.md``). The poses give that direction: the camera's
travel over the frames around the one where it saw the car nearest (:func:`travel_around`). The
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
from collections.abc import Iterator, Mapping
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from mapping.geometry.transforms import rot_y, wrap_angle
from mapping.map.landmark import Landmark
from mapping.map.observations import OBS
from mapping.map.state import FrameLog

__all__ = [
    "IdSet",
    "RoadHeadings",
    "RoadRotations",
    "calibrate",
    "fit_alignment",
    "front_back_share",
    "nearest_view",
    "snap_to_road",
    "travel_around",
    "travel_direction",
]

TRAVEL_HALF_WINDOW = 10  # frames either side of the nearest view over which the travel counts
MIN_TRAVEL_M = 2.0  # metres the camera must travel there for a direction (else: it stood)
_QUARTER = math.pi / 2
_HALF_RANGE = math.pi / 4  # deviations from the nearest road direction lie in [0, 45°]
_SIGMA_FLOOR = math.radians(0.5)
_EM_ITERATIONS = 100


@dataclass(frozen=True)
class RoadHeadings:
    """The prior on one drive: the calibration and each parked landmark's place in it.

    The arrays hold one entry per static landmark with a direction of travel (what the fit
    saw), in ascending id order.

    Attributes:
        ids: (N,) their landmark ids.
        snapped: (N,) the yaw of the road direction nearest each one's fused heading.
        posterior: (N,) each one's posterior of lining up with the road (0: not calibrated).
        front_back: (N,) :func:`front_back_share` of each (nan: not measured, as where the
            heading prior is off).
        best_score: (N,) the best inlier score of each.
        sigma_deg: the aligned cars' deviation scale on this drive (nan: not calibrated).
        aligned_share: the mixture's share of aligned cars (nan: not calibrated).
        min_posterior: the posterior :attr:`aligned` asks for.
        min_front_back: the :func:`front_back_share` :attr:`rotations` asks for besides.
    """

    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    snapped: np.ndarray = field(default_factory=lambda: np.zeros(0))
    posterior: np.ndarray = field(default_factory=lambda: np.zeros(0))
    front_back: np.ndarray = field(default_factory=lambda: np.zeros(0))
    best_score: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sigma_deg: float = math.nan
    aligned_share: float = math.nan
    min_posterior: float = math.nan
    min_front_back: float = 0.0

    @property
    def count(self) -> int:
        """Static landmarks with a direction of travel (what the fit saw)."""
        return len(self.ids)

    @property
    def seen(self) -> IdSet:
        """The ids of the static landmarks with a direction of travel."""
        return IdSet(self.ids)

    @cached_property
    def aligned_mask(self) -> np.ndarray:
        """(N,) whether each one's posterior of lining up with the road reaches
        ``min_posterior``."""
        return self.posterior >= self.min_posterior

    @cached_property
    def aligned(self) -> IdSet:
        """The ids of the static landmarks whose posterior of lining up with the road reaches
        ``min_posterior``, whatever their views say of the front
        (:mod:`mapping.labels.confirmation`'s road confirmation asks for the axis only)."""
        return IdSet(self.ids[self.aligned_mask])

    @cached_property
    def rotations(self) -> RoadRotations:
        """Landmark id → (3, 3) R_world_obj along its road direction, for the aligned
        landmarks whose views agree on the front (``min_front_back``): those the prior
        vouches for."""
        vouched = self.aligned_mask & (self.front_back >= self.min_front_back)
        return RoadRotations(self.ids[vouched], self.snapped[vouched])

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


class IdSet(AbstractSet[int]):
    """Landmark ids held in an ascending array (membership by binary search: a drive's
    calibration hands them on without building a Python set of them)."""

    def __init__(self, ids: np.ndarray):
        self._ids = ids

    def position(self, lid: object) -> int | None:
        """Where ``lid`` stands in the array (None: not held)."""
        if not isinstance(lid, int | np.integer):
            return None
        k = int(np.searchsorted(self._ids, lid))
        return k if k < len(self._ids) and int(self._ids[k]) == lid else None

    def __contains__(self, lid: object) -> bool:
        return self.position(lid) is not None

    def __iter__(self) -> Iterator[int]:
        return iter(self._ids.tolist())

    def __len__(self) -> int:
        return len(self._ids)


class RoadRotations(Mapping[int, np.ndarray]):
    """Landmark id → (3, 3) R_world_obj along its road direction (made when asked)."""

    def __init__(self, ids: np.ndarray, yaws: np.ndarray):
        self._ids, self._yaws = IdSet(ids), yaws

    def __getitem__(self, lid: int) -> np.ndarray:
        k = self._ids.position(lid)
        if k is None:
            raise KeyError(lid)
        return rot_y(float(self._yaws[k]))

    def __iter__(self) -> Iterator[int]:
        return iter(self._ids)

    def __len__(self) -> int:
        return len(self._ids)


def nearest_view(lm: Landmark) -> int:
    """The frame of the landmark's nearest view (its observation of least depth; it has one)."""
    return int(lm.obs[np.argmin(np.abs(lm.obs[:, OBS["depth"]])), OBS["frame"]])


def travel_around(frame: int, frames: FrameLog) -> float | None:
    """Yaw of the camera's travel over the added frames within :data:`TRAVEL_HALF_WINDOW` of
    ``frame`` (None where it moved less than :data:`MIN_TRAVEL_M` there)."""
    span = frames.span_between(frame - TRAVEL_HALF_WINDOW, frame + TRAVEL_HALF_WINDOW)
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
    d2, n = d**2, len(d)
    sigma, share = math.radians(10.0), 0.5
    uniform = 1.0 / _HALF_RANGE
    post = np.full(d.shape, share)
    # Each step's arithmetic on scalars in Python and once per array: a drive holds tens of
    # parked landmarks, where NumPy's per-call cost is most of an iteration.
    for _ in range(_EM_ITERATIONS):
        # Half-normal truncated to [0, π/4]: its mass there is erf(π/4 / (σ√2)).
        norm = math.sqrt(2.0 / math.pi) / sigma / math.erf(_HALF_RANGE / (sigma * math.sqrt(2)))
        aligned = share * norm * np.exp(-0.5 * (d / sigma) ** 2)
        new = aligned / (aligned + (1.0 - share) * uniform)
        weight = float(new.sum())
        share = min(max(weight / n, 1e-3), 1.0 - 1e-3)
        if weight <= 0:
            break
        sigma = max(math.sqrt(float(new @ d2) / weight), _SIGMA_FLOOR)
        converged = float(np.abs(new - post).max()) < 1e-6
        post = new
        if converged:
            break
    return sigma, share, post


def calibrate(
    ids: np.ndarray,
    deviation: np.ndarray,
    snapped: np.ndarray,
    front_back: np.ndarray,
    best_score: np.ndarray,
    min_landmarks: int,
    min_posterior: float,
    min_front_back: float = 0.0,
) -> RoadHeadings:
    """The prior over a drive's static landmarks with a direction of travel (see the module
    docstring; :class:`mapping.labels.road_ledger.RoadLedger` keeps their readings).

    Args:
        ids: (N,) their landmark ids, ascending.
        deviation: (N,) each one's deviation from its nearest road direction (:func:`snap_to_road`).
        snapped: (N,) that direction's yaw.
        front_back: (N,) each one's :func:`front_back_share`.
        best_score: (N,) each one's best inlier score.
        min_landmarks: landmarks needed to calibrate (fewer: no landmark is aligned).
        min_posterior: the posterior of being aligned a landmark needs to be snapped.
        min_front_back: the :func:`front_back_share` a snapped landmark needs to be vouched
            for (fewer: it takes part in the calibration but keeps its appearance heading).
    """
    readings = (ids, snapped, np.zeros(len(ids)), front_back, best_score)
    if len(ids) < max(min_landmarks, 1):
        return RoadHeadings(*readings, min_posterior=min_posterior, min_front_back=min_front_back)
    sigma, share, post = fit_alignment(deviation)
    return RoadHeadings(
        ids, snapped, post, front_back, best_score, math.degrees(sigma), share, min_posterior,
        min_front_back,
    )  # fmt: skip
