"""Confirmation: whether a landmark's observations around a frame vouch for a real object.

A landmark labels a frame only when the **run** of its observations around that frame is
confirmed. A run is a stretch of observations whose successive frames lie at most
``labels.frame_window`` apart (as far as a static label may lean on an observation); the runs
around frame ``k`` are those with an observation within ``frame_window`` of ``k``. A run is
confirmed

* **by score**: one of its observations scores at least ``labels.confirm_score`` (times the
  drive's score scale, :mod:`mapping.labels.score_scale`); or
* **by parallax** (``labels.parallax_confirmation``, opt-in, static landmarks): its observations that
  agree with the fused pose (at least ``labels.min_observations`` of them) follow a point
  fixed in the world rather than one fixed in the image (:func:`follows_world`).

A confident sighting confirms its own run, not another run of the same landmark far away in
time: one place can hold a run of a detector's artefacts at one time and a real car at
another (a waiting camera sees both), or a car can be joined by false detections after it
left, and the real car's confident detection must not turn the other run into labels.

Parallax is the camera's own motion used as the test. A detector's artefact tied to the image
(a reflection, a smudge, a repeated false positive) stays where it is in the image while the
camera travels, so it drifts through the world with the camera; a parked car stays put in
the world while its image moves. For each pair of successive agreeing observations ``i, j``
the test compares two predictions of observation ``j`` from observation ``i``: the same world
point, and the same point in the camera's frame carried along with the camera (its pose at
``j``). With ``S = Σ_i + Σ_j`` (the fusion's ray-anisotropic position covariances,
:mod:`mapping.map.fusion`), each pair gives ``d = |r_image|²_S − |r_world|²_S``, the log-likelihood
ratio (times two) in favour of the world. The run follows the world when ``Σ d ≥ motion.z²``
and the median pair favours it (``median d > 0``), so that two image-fixed artefacts that
happen to meet in the world once do not pass on the strength of that one pair. A camera that
does not move cannot tell the two apart (every ``d`` is 0), and such a run still needs a
confident detection.

Parallax cannot tell a parked car from a static object that the detector keeps reading as a
car (a kiosk, a hedge, a car-shaped bin): such an object is fixed in the world too, and only
the confirmation score keeps it out. That is why parallax is opt-in: it suits a detector whose
false positives come and go or stay fixed in the image, and whose low scores are real cars
it sees badly (occluded, far), as the calibrated-score model's are.

**Measured** (``selfsup3d bench-relabel --split dev|heldout --noise NAME``; recall /
precision). *Per run.* Under the harsh detector (a false positive repeats in place for a few
frames with probability 0.6) most false labels came from landmarks that mixed such runs with
a real car's detections: held out (0006-0010), 177 of 253 false labels (0006 alone gave
124). 0006's camera stands still for its first 200 frames, so an artefact fixed in the image
is fixed in the world too, and cars that later pass the same place confirmed it. Confirming
per run moved held-out harsh from 0.838 / 0.946 to 0.836 / 0.966 and default from
0.896 / 0.996 to 0.895 / 0.998, and cost the occlusion-run model 0.011 of recall (a parked
car that reappears after a longer hide must confirm again). The window is ``frame_window``'s,
not a new one: on the dev sequences 0000-0005, where the rule was tried first, gaps of
5 / 15 / 30 / 60 frames gave harsh precision 0.988 / 0.981 / 0.980 / 0.977 at recall
0.826 / 0.832 / 0.836 / 0.836 (0.971 / 0.837 with one confirmation for the whole landmark).

*Parallax* (tried on the dev sequences first, then held out once). Under the calibrated
detector (a car found with probability p scores about p) most parked cars had no detection
at ``confirm_score``. Dev static recall 0.427 → 0.574 (all cars 0.572 → 0.650, precision
0.999); held out 0.631 → 0.671 (0.695 → 0.721, precision 0.996), the other models within
+0.007 of recall and at the same precision (harsh 0.966). Without the median guard the
summed ratio alone let pairs of harsh's image-fixed runs through (dev harsh precision 0.981 →
0.973); a camera-travel threshold over the run instead of the ratio gave more false labels
at the same recall (1.5-10 m: harsh precision 0.957-0.976 at calibrated static recall
0.570-0.587) or less recall (20 m: 0.979 at 0.489). Moving landmarks are confirmed by score
alone (a lead car keeps its place in the image too): per run, held-out calibrated moving
recall fell 0.837 → 0.823.

*Parallax against world-fixed decoys* (``--noise decoys``, :mod:`mapping.benchmark.decoys`: one static
non-car every 40 m of the drive, 4-10 m to a side, read as a car 0.6 times as often and at 0.6
times the score). Parallax confirmation labelled them: held-out precision 0.753 against 0.997
without it, dev 0.811 against 0.997. Hence opt-in. (An earlier ad-hoc version, with the
calibrated detector: 0.730 against 0.995 held out.)
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mapping.labels.estimate_cache import EstimateCache
from mapping.map.config import LabelOptions, MapConfig
from mapping.map.estimate import FusionSettings
from mapping.map.landmark import Landmark
from mapping.map.observations import OBS

__all__ = ["Runs", "confirmed", "follows_world", "may_confirm", "runs"]


class Runs:
    """A landmark's observations grouped into runs (see the module docstring).

    Attributes:
        frames: (N,) observation frames, ascending.
        rows: (N,) the observation row of each, in that order.
        run_of: (N,) the run of each (0, 1, ...).
        best: (R,) each run's best score.
    """

    def __init__(self, lm: Landmark, window: int):
        self.rows = np.argsort(lm.obs[:, OBS["frame"]], kind="stable")
        self.frames = lm.obs[self.rows, OBS["frame"]]
        new_run = np.r_[True, np.diff(self.frames) > window]
        self.run_of = np.cumsum(new_run) - 1
        self.best = np.maximum.reduceat(lm.obs[self.rows, OBS["score"]], np.flatnonzero(new_run))
        self.window = window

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


def may_confirm(lm: Landmark, confirm: float, labels: LabelOptions) -> bool:
    """Whether some run of established ``lm`` can be confirmed at all: one of its inlier
    observations scores at least ``confirm``, or parallax may confirm it (a parked car, with
    ``labels.parallax_confirmation``). The labeler's cheap first cut before :func:`confirmed`."""
    return lm.best_score >= confirm or _by_parallax(lm, labels)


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
) -> bool:
    """Whether a run of ``lm``'s observations around frame ``index`` is confirmed, by score
    (an observation scoring at least ``confirm``) or by parallax (module docstring).

    Args:
        lm: an established landmark (``labels.min_observations`` inliers or more).
        index: the frame to label.
        confirm: ``labels.confirm_score`` at the drive's score scale.
        config: the map's settings.
        settings: the fusion's settings (which observations agree with the fused pose).
        T_world_cam: the pose of an added frame, by index.
        cache: where the runs and the parallax tests are kept with the fused estimate.
    """
    if lm.n_obs == 0:
        return False
    r = runs(lm, config.labels.frame_window, cache)
    near = r.near(index)
    if any(r.best[k] >= confirm for k in near):
        return True
    if not _by_parallax(lm, config.labels):
        return False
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
    fixed in the camera's frame (module docstring).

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
