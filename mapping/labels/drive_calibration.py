"""What a map measures of its drive from its own landmarks, each cached per map revision.

:class:`DriveCalibration` holds the four self-calibrations :class:`~mapping.landmark_map.LandmarkMap`
labels with; each is derived from the landmarks and the frames alone (nothing of it is stored,
so a map rebuilt from its state has the same), and computed again only when the map's revision
has moved since:

* the detector's **depth scale** (:mod:`mapping.labels.depth_scale`: parked cars triangulated from
  the poses);
* its **score scale** (:mod:`mapping.labels.score_scale`: the established landmarks' best scores,
  kept in one array as the map re-fuses them, so reading it does not visit every landmark);
* the landmarks' **existence** (:mod:`mapping.labels.existence`: hits and explained misses);
* the **road heading prior** (:mod:`mapping.labels.road_heading`: which parked cars line up with the
  road; each parked landmark's reading of the road kept as the map changes,
  :mod:`mapping.labels.road_ledger`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mapping.geometry.camera import Camera
from mapping.labels import confirmation, depth_scale, road_heading, score_scale
from mapping.labels import existence as exist
from mapping.labels.estimate_cache import EstimateCache
from mapping.labels.road_ledger import RoadLedger
from mapping.map.config import MapConfig
from mapping.map.estimate import FusionSettings
from mapping.map.landmark import Landmark
from mapping.map.state import FrameLog

__all__ = ["Calibrations", "DriveCalibration"]


@dataclass(frozen=True)
class Calibrations:
    """What a map measured of its drive at one revision, as its labels use it.

    Attributes:
        depth_scale: the detector's depth scale (1.0: off).
        score_scale: the factor on the label policy's score thresholds (1.0: off).
        existence: every landmark's existence (None: ``existence.enabled`` is off).
        road: the parked landmarks that line up with the road, by id, and their heading
            along it (empty: ``calibration.road_heading_prior`` is off).
        road_aligned: the ids of the parked landmarks that line up with the road, whatever
            their views say of the front, on a drive where the road may confirm them
            (:func:`mapping.labels.confirmation.road_confirmable`; empty: it may not, or
            ``labels.road_confirm_score`` is off).
    """

    depth_scale: float = 1.0
    score_scale: float = 1.0
    existence: exist.ExistenceView | None = None
    road: Mapping[int, np.ndarray] = field(default_factory=dict)
    road_aligned: AbstractSet[int] = frozenset()


class DriveCalibration:
    """The self-calibrations of one map (module docstring).

    Args:
        camera: the map's camera.
        config: its settings.
        settings: its landmarks' fusion settings.
        frames: its frames (read, never changed here).
        landmarks: its landmarks by id (read, never changed here).
    """

    def __init__(
        self,
        camera: Camera,
        config: MapConfig,
        settings: FusionSettings,
        frames: FrameLog,
        landmarks: Mapping[int, Landmark],
    ):
        self.camera, self.config, self._settings = camera, config, settings
        self._frames, self._landmarks = frames, landmarks
        self._established = score_scale.BestScores()  # landmarks with min_observations inliers
        prior = config.calibration.road_heading_prior
        self._road_ledger = (  # kept only where a label option reads the road
            RoadLedger(frames, landmarks, config.labels.min_observations, front_back=prior)
            if prior or config.labels.road_confirm_score is not None
            else None
        )
        self._cache: dict[str, tuple[int, Any]] = {}  # name → (revision, value)
        self._derived = EstimateCache()  # per landmark: what the calibrations derive from it

    @property
    def established(self) -> score_scale.BestScores:
        """The best inlier score of each established landmark (what the score scale reads)."""
        return self._established

    def file(self, lm: Landmark) -> None:
        """Counts a new or re-fused landmark among the established ones (whose best scores
        measure the score scale) while it has ``labels.min_observations`` inliers, and marks
        its reading of the road for an update."""
        if lm.n_inliers >= self.config.labels.min_observations:
            self._established.set(lm.id, lm.best_score)
        else:
            self._established.remove(lm.id)
        if self._road_ledger is not None:
            self._road_ledger.mark(lm.id)

    def forget(self, lid: int) -> None:
        """Drops a landmark the map no longer holds."""
        self._established.remove(lid)
        if self._road_ledger is not None:
            self._road_ledger.remove(lid)

    def clear(self) -> None:
        """Drops every landmark (the map is being rebuilt)."""
        self._established.clear()
        if self._road_ledger is not None:
            self._road_ledger.clear()

    def at(self, revision: int) -> Calibrations:
        """All four at ``revision`` (each computed once per revision, and only where on)."""
        existence = self.existence(revision) if self.config.existence.enabled else None
        road = self._road(revision)
        return Calibrations(
            self.depth_scale(revision), self.score_scale(revision), existence,
            road.rotations if self.config.calibration.road_heading_prior else {},
            self.road_confirmable(revision),
        )  # fmt: skip

    def road_confirmable(self, revision: int) -> AbstractSet[int]:
        """The parked landmarks the road may confirm on this drive
        (:func:`mapping.labels.confirmation.road_confirmable`; empty while
        ``labels.road_confirm_score`` is off)."""
        labels = self.config.labels
        if labels.road_confirm_score is None:
            return frozenset()
        th = score_scale.thresholds(labels, self.score_scale(revision))
        road = th.road_confirm
        assert road is not None
        return self._at("road_confirmable", revision, lambda: confirmation.road_confirmable(
            self._road(revision), th.confirm, road, labels,
        ))  # fmt: skip

    def _at(self, name: str, revision: int, compute: Callable[[], Any]) -> Any:
        """``compute()``'s value at ``revision``, computed once per revision."""
        cached = self._cache.get(name)
        if cached is None or cached[0] != revision:
            cached = self._cache[name] = (revision, compute())
        return cached[1]

    def _in_id_order(self) -> list[Landmark]:
        return [self._landmarks[i] for i in sorted(self._landmarks)]

    def existence(self, revision: int) -> exist.ExistenceView:
        """Every landmark's existence and the detector's calibration on this drive (one pass
        over the frames to compute)."""
        return self._at("existence", revision, lambda: exist.existence_view(
            self.camera, self._frames, self._in_id_order(), self._settings, self.config,
        ))  # fmt: skip

    def road_headings(self, revision: int) -> road_heading.RoadHeadings:
        """The road heading prior on this drive (empty while
        ``calibration.road_heading_prior`` is off)."""
        if not self.config.calibration.road_heading_prior:
            return road_heading.RoadHeadings()
        return self._road(revision)

    def _road(self, revision: int) -> road_heading.RoadHeadings:
        """The road's calibration on this drive, wherever a label option reads it (the
        heading prior, or the road confirmation: :mod:`mapping.labels.confirmation`)."""
        c, ledger = self.config.calibration, self._road_ledger
        if ledger is None:
            return road_heading.RoadHeadings()
        return self._at("road", revision, lambda: ledger.headings(
            c.road_heading_landmarks, c.road_heading_posterior, c.road_heading_front_back,
        ))  # fmt: skip

    def depth_scale(self, revision: int) -> float:
        """The detector's depth scale on this drive (1.0: off)."""
        if self.config.calibration.depth_scale_landmarks <= 0:
            return 1.0
        return self._at("depth", revision, lambda: depth_scale.estimate(
            self._landmarks.values(), self._frames, self.camera, self.config, self._settings,
            self._derived,
        ))  # fmt: skip

    def score_scale(self, revision: int) -> float:
        """The factor on the label policy's score thresholds on this drive (1.0: off, or the
        detector's scores suit the thresholds)."""
        c = self.config.calibration
        if c.score_scale_landmarks <= 0:
            return 1.0
        return self._at("score", revision, lambda: score_scale.estimate(
            self._established.scores(), c.score_scale_landmarks, c.score_reference,
        ))  # fmt: skip
