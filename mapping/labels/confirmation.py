"""Confirmation: whether a landmark's observations around a frame vouch for a real object.

A landmark labels a frame only when the **run** of its observations around that frame is
confirmed. A run is a stretch of observations whose successive frames lie at most
``labels.frame_window`` apart (as far as a static label may lean on an observation); the runs
around frame ``k`` are those with an observation within ``frame_window`` of ``k``. A run is
confirmed

* **by score**: one of its observations scores at least ``labels.confirm_score`` (times the
  drive's score scale, :mod:`mapping.labels.score_scale`); or
* **by parallax** (``labels.parallax_confirmation``, opt-in, static landmarks): its observations
  that agree with the fused pose (at least ``labels.min_observations`` of them) follow a point
  fixed in the world rather than one fixed in the image (:func:`follows_world`); or
* **by the road** (``labels.road_confirm_score``, static landmarks): one of its
  observations scores at least ``labels.road_confirm_score`` (times the score scale) and the
  landmark lines up with the road (:func:`confirmed_by_road`), on a drive whose low scores
  the road vouches for (:func:`road_confirmable`).

A confident sighting confirms its own run, not another run of the same landmark far away in
time: one place can hold a detector's artefacts at one time and a real car at another (a
waiting camera sees both), or a car can be joined by false detections after it left, and the
real car's confident detection must not turn the other run into labels.

Parallax (:func:`follows_world`) uses the camera's own motion: an artefact tied to the image
drifts through the world with the camera, a parked car stays put. A camera that does not move
cannot tell them apart, and moving landmarks are confirmed by score alone (a lead car keeps
its place in the image too). Parallax cannot tell a parked car from a static object the
detector keeps reading as a car (a kiosk, a hedge): hence opt-in. The road
(:func:`road_confirmable`) can: parked cars line up with it, such objects head any way.
Measurements of both: ``bench/RESULTS.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Set

import numpy as np
from scipy.special import bdtrc

from mapping.labels.estimate_cache import EstimateCache
from mapping.labels.road_heading import RoadHeadings
from mapping.map.config import LabelOptions, MapConfig
from mapping.map.estimate import FusionSettings
from mapping.map.landmark import Landmark
from mapping.map.observations import OBS

__all__ = [
    "Runs",
    "confirmed",
    "confirmed_by_road",
    "follows_world",
    "may_confirm",
    "road_confirmable",
    "runs",
]


class Runs:
    """A landmark's observations grouped into runs (see the module docstring).

    Attributes:
        frames: (N,) observation frames, ascending.
        rows: (N,) the observation row of each, in that order.
        run_of: (N,) the run of each (0, 1, ...).
        best: (R,) each run's best score.
        first, last: (R,) each run's first and last frame.
    """

    def __init__(self, lm: Landmark, window: int):
        self.rows = np.argsort(lm.obs[:, OBS["frame"]], kind="stable")
        self.frames = lm.obs[self.rows, OBS["frame"]]
        new_run = np.r_[True, np.diff(self.frames) > window]
        self.run_of = np.cumsum(new_run) - 1
        starts = np.flatnonzero(new_run)
        self.best = np.maximum.reduceat(lm.obs[self.rows, OBS["score"]], starts)
        self.first = self.frames[starts]
        self.last = self.frames[np.r_[starts[1:], len(self.frames)] - 1]
        self.window = window
        self._reach: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def confirmed_by_score(self, index: int, confirm: float) -> bool:
        """Whether a run near ``index`` (:meth:`near`) has an observation scoring at least
        ``confirm``.

        A run has an observation within ``window`` of ``index`` exactly when ``index`` lies in
        ``[first − window, last + window]`` (its successive frames are at most ``window``
        apart), so the frames the confident runs confirm are a few sorted intervals, found
        once per threshold.
        """
        reach = self._reach.get(confirm)
        if reach is None:
            confident = self.best >= confirm
            reach = (self.first[confident] - self.window, self.last[confident] + self.window)
            self._reach[confirm] = reach
        lo, hi = reach
        i = int(hi.searchsorted(index))  # the first interval that does not end before index
        return i < len(hi) and lo[i] <= index

    def near(self, index: int) -> range:
        """The runs with an observation within ``window`` frames of ``index``."""
        lo = int(self.frames.searchsorted(index - self.window, "left"))
        hi = int(self.frames.searchsorted(index + self.window, "right"))
        return range(self.run_of[lo], self.run_of[hi - 1] + 1) if lo < hi else range(0)

    def rows_of(self, run: int) -> np.ndarray:
        """The observation rows of ``run``, in frame order."""
        return self.rows[self.run_of == run]


def runs(lm: Landmark, window: int, cache: EstimateCache | None = None) -> Runs:
    """``lm``'s runs at gaps of more than ``window`` frames (kept in ``cache``, if given, with
    its fused estimate)."""
    if cache is None:
        return Runs(lm, window)
    return cache.get(lm, ("runs", window, lm.n_obs), lambda: Runs(lm, window))


def may_confirm(
    lm: Landmark,
    confirm: float,
    labels: LabelOptions,
    road_confirm: float | None = None,
    aligned: Set[int] = frozenset(),
) -> bool:
    """Whether some run of established ``lm`` can be confirmed at all: one of its inlier
    observations scores at least ``confirm``, parallax may confirm it (a parked car, with
    ``labels.parallax_confirmation``), or the road may (:func:`confirmed_by_road`). The
    labeler's cheap first cut before :func:`confirmed`."""
    return (
        lm.best_score >= confirm or _by_parallax(lm, labels) or _by_road(lm, road_confirm, aligned)
    )


def _by_road(lm: Landmark, road_confirm: float | None, aligned: Set[int]) -> bool:
    return (
        road_confirm is not None
        and lm.status == "static"
        and lm.id in aligned
        and lm.best_score >= road_confirm
    )


def road_confirmable(
    road: RoadHeadings, confirm: float, road_confirm: float, labels: LabelOptions
) -> Set[int]:
    """The parked landmarks the road may confirm on this drive: those that line up with it
    (``road.aligned``) where the drive's low-scoring parked landmarks are mostly cars by the
    road's measure, else none.

    Most parked cars line up with the road, while a static object read as a car, or clutter of
    image-locked artefacts, heads any way. A detector whose score says how likely it found the
    car leaves many real parked cars below ``confirm_score``; one whose well-seen cars all score
    high leaves mostly such objects there. Among the drive's parked landmarks that score below
    ``confirm_score`` but at least ``road_confirm_score``, the share that line up with the road
    is compared with the share among its confident ones (cars) and with the share random
    headings reach (clutter): only where the low-scoring ones line up more often than clutter
    would (a binomial test at ``labels.road_confirm_alpha``) and the estimated share of cars
    among those that line up reaches ``labels.road_confirm_purity`` does the road confirm them.

    Args:
        road: the road's calibration on this drive (with each landmark's best inlier score).
        confirm: ``labels.confirm_score`` at the drive's score scale.
        road_confirm: ``labels.road_confirm_score`` at the drive's score scale.
        labels: the label options (``road_confirm_alpha``, ``road_confirm_purity``).
    """
    clutter = road.clutter_share()
    score, aligned = road.best_score, road.aligned_mask
    confident = score >= confirm
    low = (score >= road_confirm) & (score < confirm)
    n_confident, n_low = int(confident.sum()), int(low.sum())
    if not n_confident or not n_low or math.isnan(clutter):
        return frozenset()
    cars = int(aligned[confident].sum()) / n_confident
    k = int(aligned[low].sum())
    if cars <= clutter or k == 0 or _binomial_tail(k, n_low, clutter) > labels.road_confirm_alpha:
        return frozenset()
    share = k / n_low
    car_share = min(max((share - clutter) / (cars - clutter), 0.0), 1.0)
    if car_share * cars / share < labels.road_confirm_purity:
        return frozenset()
    return road.aligned


def _binomial_tail(k: int, n: int, p: float) -> float:
    """P(X ≥ k) for X ~ Binomial(n, p) (SciPy's complemented binomial distribution: a sum
    of ``comb(n, j)`` terms overflows a float from n ≈ 1,030)."""
    return float(bdtrc(k - 1, n, p))


def confirmed_by_road(
    lm: Landmark,
    index: int,
    road_confirm: float | None,
    aligned: Set[int],
    labels: LabelOptions,
    settings: FusionSettings,
    cache: EstimateCache | None = None,
) -> bool:
    """Whether a run of static ``lm``'s observations around frame ``index`` is confirmed by
    the road: ``lm`` lines up with the road, and a run near ``index`` has an observation
    scoring at least ``road_confirm`` and ``labels.min_observations`` observations that agree
    with the fused pose (a few image-locked artefacts joined to one landmark do not).

    Args:
        lm: an established landmark.
        index: the frame to label.
        road_confirm: ``labels.road_confirm_score`` at the drive's score scale (None: off).
        aligned: the ids of the parked landmarks whose posterior of lining up with the road
            reaches ``calibration.road_heading_posterior`` on this drive
            (:class:`mapping.labels.road_heading.RoadHeadings`).
        labels: the label options (``frame_window``: the runs' gap; ``min_observations``).
        settings: the fusion's settings (which observations agree with the fused pose).
        cache: where the runs are kept with the fused estimate.
    """
    if road_confirm is None or lm.n_obs == 0 or not _by_road(lm, road_confirm, aligned):
        return False
    r = runs(lm, labels.frame_window, cache)
    if not r.confirmed_by_score(index, road_confirm):
        return False
    agreeing = lm.agreeing_mask(settings)
    for k in r.near(index):
        rows = r.rows_of(k)
        scores = lm.obs[rows, OBS["score"]]
        if scores.max() >= road_confirm and agreeing[rows].sum() >= labels.min_observations:
            return True
    return False


def _by_parallax(lm: Landmark, labels: LabelOptions) -> bool:
    return labels.parallax_confirmation and lm.status == "static"


def confirmed(
    lm: Landmark,
    index: int,
    confirm: float,
    config: MapConfig,
    settings: FusionSettings,
    T_world_cam: Callable[[int], np.ndarray],
    cache: EstimateCache,
    road_confirm: float | None = None,
    aligned: Set[int] = frozenset(),
) -> bool:
    """Whether a run of ``lm``'s observations around frame ``index`` is confirmed, by score
    (an observation scoring at least ``confirm``), by the road (:func:`confirmed_by_road`) or
    by parallax (module docstring).

    Args:
        lm: an established landmark (``labels.min_observations`` inliers or more).
        index: the frame to label.
        confirm: ``labels.confirm_score`` at the drive's score scale.
        config: the map's settings.
        settings: the fusion's settings (which observations agree with the fused pose).
        T_world_cam: the pose of an added frame, by index.
        cache: where the runs and the parallax tests are kept with the fused estimate.
        road_confirm: ``labels.road_confirm_score`` at the drive's score scale (None: off).
        aligned: the parked landmarks the road may confirm on this drive
            (:func:`road_confirmable`).
    """
    if lm.n_obs == 0:
        return False
    r = runs(lm, config.labels.frame_window, cache)
    if r.confirmed_by_score(index, confirm):
        return True
    if confirmed_by_road(lm, index, road_confirm, aligned, config.labels, settings, cache):
        return True
    if not _by_parallax(lm, config.labels):
        return False
    near = r.near(index)
    agreeing = lm.agreeing_mask(settings)
    for k in near:

        def parallax(k: int = k) -> bool:
            rows = r.rows_of(k)
            rows = rows[agreeing[rows]]
            return len(rows) >= config.labels.min_observations and follows_world(
                lm.obs[rows, OBS["loc"]],
                lm.cached_weights(settings.noise, rows)[1],
                np.stack([T_world_cam(int(f)) for f in lm.obs[rows, OBS["frame"]]]),
                config.motion.z,
            )

        if cache.get(lm, ("parallax", r.window, lm.n_obs, k), parallax):
            return True
    return False


def follows_world(points: np.ndarray, info: np.ndarray, T_world_cam: np.ndarray, z: float) -> bool:
    """Whether successive observations follow a point fixed in the world rather than one
    fixed in the camera's frame.

    An artefact tied to the image (a reflection, a repeated false positive) drifts through the
    world with the camera; a parked car stays put while its image moves. For each pair of
    successive observations ``i, j`` the test predicts observation ``j`` from ``i`` twice: the
    same world point, and the same point in the camera's frame carried along with the camera
    (its pose at ``j``). With ``S = Σ_i + Σ_j`` (the fusion's ray-anisotropic position
    covariances, :mod:`mapping.map.fusion`), each pair gives ``d = |r_image|²_S − |r_world|²_S``,
    twice the log-likelihood ratio in favour of the world. The run follows the world when
    ``Σ d ≥ z²`` and the median pair favours it (``median d > 0``), so that two image-fixed
    artefacts that meet in the world once do not pass on that one pair. A camera that does not
    move cannot tell the two apart (every ``d`` is 0).

    Args:
        points: (N, 3) observed positions, world frame, in frame order.
        info: (N, 3, 3) their unweighted information matrices.
        T_world_cam: (N, 4, 4) the camera's pose at each.
        z: significance: the summed log-likelihood ratio (× 2) must reach ``z²``.
    """
    if len(points) < 2:
        return False
    R, c = T_world_cam[:, :3, :3], T_world_cam[:, :3, 3]
    S_inv = np.linalg.inv(np.linalg.inv(info[:-1]) + np.linalg.inv(info[1:]))
    world = points[1:] - points[:-1]
    in_camera = np.einsum("nji,nj->ni", R[:-1], points[:-1] - c[:-1])  # camera coordinates
    image = points[1:] - (np.einsum("nij,nj->ni", R[1:], in_camera) + c[1:])
    d = np.einsum("ni,nij,nj->n", image, S_inv, image) - np.einsum(
        "ni,nij,nj->n", world, S_inv, world
    )
    return bool(d.sum() >= z * z and np.median(d) > 0)
