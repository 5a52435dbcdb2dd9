"""One landmark: its observation table, descriptor bank and fused estimate.

The entity of :mod:`mapping.landmark_map` (which owns association and the map). Observations
are rows of a float64 table whose columns are named by :data:`OBS`; all positions are in the
world frame. A landmark is given the values it fuses with (:class:`FusionSettings`, built
from the map's :class:`~mapping.map.config.MapConfig` in one place,
:func:`mapping.landmark_map.fusion_settings`), not the map's whole configuration.
"""

from __future__ import annotations

import math

import numpy as np

from mapping.map import estimate as est
from mapping.map import fusion
from mapping.map.estimate import Estimate, FusionSettings
from mapping.map.motion import MotionFit, fit_constant_velocity
from mapping.map.observations import N_COLUMNS, OBS, ObservationNoise, Weights, weights

__all__ = ["Landmark"]


class Landmark:
    """Observations of one object and their fusion (see :mod:`mapping.map.fusion`)."""

    def __init__(self, landmark_id: int, type_: str = "Car"):
        self.id = int(landmark_id)
        self.type = type_
        self.obs = np.zeros((0, N_COLUMNS))
        self.descriptors = np.zeros((0, 32), dtype=np.uint8)
        self.estimate = Estimate()  # the fused estimate (see :meth:`fuse`)
        self._frames = np.zeros(0, dtype=np.int64)
        # Leading rows of ``obs`` that the map's stored copy already holds (see
        # :func:`mapping.map.landmark_record.to_record`): appends leave them as they are; a
        # removal or a merge rewrites them all (0).
        self.obs_stored = 0
        self._row_of: dict[int, int] | None = None  # frame → its (first) row; None: unbuilt
        # Per-row fusion weights of ``obs`` (see :meth:`weights`), kept in step with appends
        # and dropped when rows are removed or reordered: (noise model, info, info_unit,
        # w_pos, w_rot). Row-wise and exact: the same numbers as recomputing them.
        self._weight_cache: tuple | None = None
        # The landmark's own results that depend only on its fused estimate (the track and
        # local motion fits, which observations agree), dropped whenever it is recomputed.
        self._derived: dict = {}

    # -------------------------------------------------------------- the fused estimate

    @property
    def status(self) -> str:
        return self.estimate.status

    @property
    def location(self) -> np.ndarray:
        return self.estimate.location

    @property
    def R(self) -> np.ndarray:
        return self.estimate.R

    @property
    def dims(self) -> np.ndarray:
        return self.estimate.dims

    @property
    def anchor(self) -> np.ndarray:
        return self.estimate.anchor

    @property
    def velocity(self) -> np.ndarray:
        return self.estimate.velocity

    @property
    def n_inliers(self) -> int:
        return self.estimate.n_inliers

    @property
    def quality(self) -> float:
        return self.estimate.quality

    @property
    def best_score(self) -> float:
        return self.estimate.best_score

    @property
    def agreement(self) -> float:
        return self.estimate.agreement

    @property
    def mean_depth(self) -> float:
        return self.estimate.mean_depth

    @property
    def mean_frame(self) -> float:
        return self.estimate.mean_frame

    @property
    def speed_bound(self) -> float:
        return self.estimate.speed_bound

    # -------------------------------------------------------------- observations

    @property
    def n_obs(self) -> int:
        return len(self.obs)

    def add(self, row: np.ndarray, descriptors: np.ndarray | None, max_descriptors: int) -> None:
        self.obs = np.vstack([self.obs, row[None]])  # appended: the weight cache stays valid
        self._frames = np.sort(self.obs[:, OBS["frame"]].astype(np.int64))
        if self._row_of is not None:
            self._row_of.setdefault(int(row[OBS["frame"]]), len(self.obs) - 1)
        if descriptors is not None and len(descriptors):
            bank = np.vstack([self.descriptors, descriptors])
            self.descriptors = bank[-max_descriptors:]

    def remove_frame(self, index: int) -> None:
        self.obs = self.obs[self.obs[:, OBS["frame"]] != index]
        self.obs_stored = 0
        self._row_of = None
        self._weight_cache = None
        self._frames = np.sort(self.obs[:, OBS["frame"]].astype(np.int64))

    def absorb(self, other: Landmark, max_descriptors: int) -> None:
        """Takes over the observations and descriptors of ``other``."""
        self.obs = np.vstack([self.obs, other.obs])
        self.obs = self.obs[np.argsort(self.obs[:, OBS["frame"]], kind="stable")]
        self.obs_stored = 0
        self._row_of = None
        self._weight_cache = None
        self._frames = np.sort(self.obs[:, OBS["frame"]].astype(np.int64))
        self.descriptors = np.vstack([self.descriptors, other.descriptors])[-max_descriptors:]

    def load(self, obs: np.ndarray, descriptors: np.ndarray, estimate: Estimate) -> None:
        """Sets the observation table, descriptor bank and estimate of a stored landmark (all
        rows count as stored; see :mod:`mapping.map.landmark_record`)."""
        self.estimate = estimate
        self.obs = obs
        self.obs_stored = len(obs)
        self._row_of = None
        self._weight_cache = None
        self._frames = np.sort(obs[:, OBS["frame"]].astype(np.int64))
        self.descriptors = descriptors

    @property
    def observed_frames(self) -> np.ndarray:
        """(n_obs,) int64 frame indices of the observations, ascending."""
        return self._frames

    def observed_in(self, index: int) -> bool:
        i = self._frames.searchsorted(index)
        return bool(i < len(self._frames) and self._frames[i] == index)

    def shares_frames(self, other: Landmark) -> bool:
        return bool(np.intersect1d(self._frames, other._frames).size)

    def observation(self, index: int) -> np.ndarray | None:
        """The observation row of frame ``index`` (None: not observed there)."""
        if self._row_of is None:
            self._row_of = {}
            for i, frame in enumerate(self.obs[:, OBS["frame"]].tolist()):
                self._row_of.setdefault(int(frame), i)
        row = self._row_of.get(index)
        return None if row is None else self.obs[row]

    def observed_box(self, index: int) -> np.ndarray | None:
        """(4,) the 2D box of the observation in frame ``index`` (None: none, or not stored)."""
        row = self.observation(index)
        if row is None:
            return None
        box = row[OBS["bbox"]]
        return box if np.all(np.isfinite(box)) else None

    def gap_to(self, index: int) -> int:
        """Frames between ``index`` and the nearest observation (large if none)."""
        if len(self._frames) == 0:
            return 1 << 30
        i = self._frames.searchsorted(index)
        best = 1 << 30
        if i < len(self._frames):
            best = int(self._frames[i] - index)
        if i > 0:
            best = min(best, int(index - self._frames[i - 1]))
        return best

    def spans(self, index: int) -> bool:
        return bool(len(self._frames) and self._frames[0] <= index <= self._frames[-1])

    # -------------------------------------------------------------- fusion

    def cached_weights(self, noise: ObservationNoise, rows: np.ndarray | None = None) -> Weights:
        """:func:`~mapping.map.observations.weights` of all observations (or of the ``rows``
        mask/indices), cached.

        Only the rows appended since the previous call are computed; the result is
        identical to ``weights(self.obs[rows], noise)``.
        """
        c = key = noise
        cache = self._weight_cache
        n = len(self.obs)
        if cache is None or cache[0] != key or len(cache[3]) > n:
            cache = (key, *weights(self.obs, c))
        elif len(cache[3]) < n:
            new = weights(self.obs[len(cache[3]) :], c)
            cache = (
                key,
                *(np.concatenate([old, x]) for old, x in zip(cache[1:], new, strict=True)),
            )
        self._weight_cache = cache
        whole = Weights(*cache[1:])
        return whole if rows is None else whole.rows(rows)

    def fuse(self, settings: FusionSettings) -> None:
        """Recomputes the fused estimate and the static/moving status from all observations
        (:func:`mapping.map.estimate.fuse`)."""
        self._derived = {}
        self.estimate = est.fuse(self.obs, self.cached_weights(settings.noise), settings)
        self._derived[("track_fit", settings.noise)] = self.estimate.track

    def moving_pose(
        self, index: int, settings: FusionSettings
    ) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """(location (3,), R (3, 3), driven) of a moving landmark at frame ``index`` from a
        local fit; ``driven``: the heading comes from the direction of travel
        (:func:`mapping.map.estimate.heading_from_track`), not from appearance alone.

        The window is centred on the observed frame nearest ``index``, so the same code
        interpolates inside the track and extrapolates a frame or two beyond it.
        """
        if len(self._frames) == 0:
            return None
        c = settings
        frames = self.obs[:, OBS["frame"]]
        nearest = float(frames[np.abs(frames - index).argmin()])
        # The local fit depends only on the window around ``nearest``: cached until refused.
        key = ("moving_pose", nearest, c)
        if key not in self._derived:
            local = np.abs(frames - nearest) <= c.moving_window
            obs = self.obs[local]
            info, info_unit, _, w_rot = self.cached_weights(c.noise, local)
            fit = fit_constant_velocity(obs[:, OBS["loc"]], obs[:, OBS["frame"]], info)
            fixed = None
            if fit is None:
                fixed = fusion.fuse_position(obs[:, OBS["loc"]], info, info_unit, 1e9, 0)[0]
            R_local = obs[:, OBS["R"]].reshape(-1, 3, 3)
            R, _ = est.orientation(R_local, w_rot, math.radians(c.axis_tolerance_deg))
            driven = False
            if c.motion_heading and self.status == "moving":
                # Only where the motion test found motion: a parked car's apparent drift (a
                # depth scale error times the ego motion) must not turn it.
                track = self.track_fit(c.noise)
                R, driven = est.heading_from_track(R, fit, track, est.ego_travel(self.obs), c)
            self._derived[key] = (fit, fixed, R, driven)
        fit, fixed, R, driven = self._derived[key]
        location = fit.at(float(index)) if fit is not None else fixed
        return location, R, driven

    def moving_speed_sigma(self, index: int, settings: FusionSettings) -> float:
        """|σ_v| (metres per frame) of the local fit :meth:`moving_pose` uses at frame
        ``index`` (inf: no fit): how fast the fit's position uncertainty grows away from its
        observations."""
        if self.moving_pose(index, settings) is None:
            return math.inf
        frames = self.obs[:, OBS["frame"]]
        nearest = float(frames[np.abs(frames - index).argmin()])
        fit = self._derived[("moving_pose", nearest, settings)][0]
        if fit is None:
            return math.inf
        return math.sqrt(float(fit.velocity_sigma @ fit.velocity_sigma))

    def track_fit(self, noise: ObservationNoise) -> MotionFit | None:
        """The constant-velocity fit of all observations (None: too few). Cached until refused."""
        key = ("track_fit", noise)
        if key not in self._derived:
            self._derived[key] = est.track_fit(self.obs, self.cached_weights(noise))
        return self._derived[key]

    def agreeing_mask(self, settings: FusionSettings) -> np.ndarray:
        """(N,) bool: the observations the fused position keeps as inliers (normalised
        residual at most ``outlier_threshold``). Cached until refused."""
        c = settings
        key = ("agreeing", c.outlier_threshold, c.noise)
        if key not in self._derived:
            _, info_unit, _, _ = self.cached_weights(c.noise)
            residual = fusion.normalised_residuals(
                self.obs[:, OBS["loc"]], self.location, info_unit
            )
            self._derived[key] = residual <= c.outlier_threshold
        return self._derived[key]

    def agreeing_rows(self, settings: FusionSettings) -> np.ndarray:
        """(M, N_COLUMNS) the observations the fused position keeps as inliers."""
        return self.obs[self.agreeing_mask(settings)]

    def agreeing_frames(self, settings: FusionSettings) -> np.ndarray:
        """Frames (ascending) of the observations the fused position keeps as inliers."""
        return np.sort(self.obs[self.agreeing_mask(settings), OBS["frame"]])

    def fused_origin(self, settings: FusionSettings) -> np.ndarray:
        """Where the fused (static) position is seen from: the inlier observations' camera
        centres averaged with the fusion's own information weights, so that rescaling the
        fused position about it equals fusing rescaled observations."""
        keep = self.agreeing_mask(settings)
        if not keep.any():
            keep = np.ones_like(keep)
        info = self.cached_weights(settings.noise)[0][keep]
        b = np.einsum("nij,nj->i", info, self.obs[keep, OBS["cam"]])
        return np.linalg.solve(info.sum(axis=0), b)

    def nearest_pose(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(location, R) of the observation nearest in time to frame ``index``."""
        obs = self.obs
        row = obs[0] if len(obs) == 1 else obs[np.abs(obs[:, OBS["frame"]] - index).argmin()]
        return row[OBS["loc"]], row[OBS["R"]].reshape(3, 3)

    def predict(self, index: int, settings: FusionSettings) -> tuple[np.ndarray, np.ndarray]:
        """Expected (location, R) at frame ``index`` for association."""
        if self.status == "moving":
            pose = self.moving_pose(index, settings)
            if pose is not None:
                return pose[0], pose[1]
        return self.location, self.R
