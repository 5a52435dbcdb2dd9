"""One landmark: its observation table, descriptor bank and fused estimate.

The entity of :mod:`mapping.landmark_map` (which owns association and the map). Observations
are rows of a float64 table whose columns are named by :data:`OBS`; all positions are in the
world frame. A landmark is given the values it fuses with (:class:`FusionSettings`, built
from the map's :class:`~mapping.map.config.MapConfig` in one place,
:func:`mapping.landmark_map.fusion_settings`), not the map's whole configuration.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from mapping.map import estimate as est
from mapping.map import fusion
from mapping.map.estimate import Estimate, FusionSettings
from mapping.map.motion import MotionFit, fit_constant_velocity
from mapping.map.observations import N_COLUMNS, OBS, ObservationNoise, Weights, weights

__all__ = ["Landmark"]

T = TypeVar("T")
# A moving landmark's local fit (Landmark._local_fit): the constant-velocity fit (None: too
# few observations), the fixed position used without one, the orientation and whether the
# direction of travel set it.
_LocalFit = tuple[MotionFit | None, np.ndarray | None, np.ndarray, bool]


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
        frame = int(row[OBS["frame"]])
        if len(self._frames) == 0 or frame >= self._frames[-1]:  # frames arriving in order
            self._frames = np.append(self._frames, frame)
        else:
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

    def _rows(self) -> dict[int, int]:
        """Frame → its first row of ``obs``, built when first asked for."""
        if self._row_of is None:
            self._row_of = {}
            for i, frame in enumerate(self.obs[:, OBS["frame"]].tolist()):
                self._row_of.setdefault(int(frame), i)
        return self._row_of

    def observation(self, index: int) -> np.ndarray | None:
        """The observation row of frame ``index`` (None: not observed there)."""
        row = self._rows().get(index)
        return None if row is None else self.obs[row]

    def _nearest_row(self, index: int) -> int:
        """The row of the observation nearest in time to frame ``index`` (observations exist):
        the first row whose frame is nearest, as ``argmin`` of ``|frame − index|`` over the
        rows gives it, found from the sorted frames."""
        frames, rows = self._frames, self._rows()
        i = int(frames.searchsorted(index))
        if i == 0:
            return rows[int(frames[0])]
        before = int(frames[i - 1])
        if i == len(frames):
            return rows[before]
        after = int(frames[i])
        if index - before < after - index:
            return rows[before]
        if after - index < index - before:
            return rows[after]
        return min(rows[before], rows[after])  # equally near: the one whose row comes first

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
        if cache is None or (cache[0] is not key and cache[0] != key) or len(cache[3]) > n:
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

    def _derive(self, key: tuple, given: object, compute: Callable[[], T]) -> T:
        """``compute()`` for ``key`` under ``given`` (the settings it depends on), kept until
        the landmark is fused again. ``given`` is compared by identity first: a map passes the
        same settings every time, and hashing them costs more than most of these lookups."""
        found = self._derived.get(key)
        if found is None or (found[0] is not given and found[0] != given):
            found = (given, compute())
            self._derived[key] = found
        return found[1]

    def fuse(self, settings: FusionSettings) -> None:
        """Recomputes the fused estimate and the static/moving status from all observations
        (:func:`mapping.map.estimate.fuse`)."""
        self._derived = {}
        self.estimate = est.fuse(self.obs, self.cached_weights(settings.noise), settings)
        self._derived[("track_fit",)] = (settings.noise, self.estimate.track)

    def moving_pose(
        self, index: int, settings: FusionSettings
    ) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """(location (3,), R (3, 3), driven) of a moving landmark at frame ``index`` from a
        local fit; ``driven``: the heading comes from the direction of travel
        (:func:`mapping.map.estimate.heading_from_track`), not from appearance alone.

        The window is centred on the observed frame nearest ``index``, so the same code
        interpolates inside the track and extrapolates a frame or two beyond it.
        """
        local = self._local(index, settings)
        if local is None:
            return None
        fit, fixed, R, driven = local
        location = fit.at(float(index)) if fit is not None else fixed
        assert location is not None  # a local fit without a constant-velocity fit is fixed
        return location, R, driven

    def _local(self, index: int, settings: FusionSettings) -> _LocalFit | None:
        """The local fit :meth:`moving_pose` places the landmark by at frame ``index`` (None:
        no observations). It depends only on the window around the observed frame nearest
        ``index``: kept until the landmark is fused again."""
        if len(self._frames) == 0:
            return None
        nearest = float(self.obs[self._nearest_row(index), OBS["frame"]])
        return self._derive(
            ("moving_pose", nearest), settings, lambda: self._local_fit(nearest, settings)
        )

    def _local_fit(self, nearest: float, settings: FusionSettings) -> _LocalFit:
        """(fit, fixed position where there is no fit, R, driven) of the observations within
        ``moving_window`` frames of observed frame ``nearest``."""
        c = settings
        local = np.abs(self.obs[:, OBS["frame"]] - nearest) <= c.moving_window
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
        return fit, fixed, R, driven

    def moving_speed_sigma(self, index: int, settings: FusionSettings) -> float:
        """|σ_v| (metres per frame) of the local fit :meth:`moving_pose` uses at frame
        ``index`` (inf: no fit): how fast the fit's position uncertainty grows away from its
        observations."""
        local = self._local(index, settings)
        if local is None or local[0] is None:
            return math.inf
        sigma = local[0].velocity_sigma
        return math.sqrt(float(sigma @ sigma))

    def track_fit(self, noise: ObservationNoise) -> MotionFit | None:
        """The constant-velocity fit of all observations (None: too few). Cached until refused."""
        return self._derive(
            ("track_fit",), noise, lambda: est.track_fit(self.obs, self.cached_weights(noise))
        )

    def agreeing_mask(self, settings: FusionSettings) -> np.ndarray:
        """(N,) bool: the observations the fused position keeps as inliers (normalised
        residual at most ``outlier_threshold``). Cached until refused."""
        c = settings

        def agreeing() -> np.ndarray:
            _, info_unit, _, _ = self.cached_weights(c.noise)
            residual = fusion.normalised_residuals(
                self.obs[:, OBS["loc"]], self.location, info_unit
            )
            return residual <= c.outlier_threshold

        return self._derive(("agreeing", c.outlier_threshold), c.noise, agreeing)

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
        row = self.obs[self._nearest_row(index)]
        return row[OBS["loc"]], row[OBS["R"]].reshape(3, 3)

    def predict(self, index: int, settings: FusionSettings) -> tuple[np.ndarray, np.ndarray]:
        """Expected (location, R) at frame ``index`` for association."""
        if self.status == "moving":
            pose = self.moving_pose(index, settings)
            if pose is not None:
                return pose[0], pose[1]
        return self.location, self.R
