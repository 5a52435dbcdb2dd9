"""Each parked landmark's reading of the road, kept up to date as the map changes.

The road's calibration (:func:`mapping.labels.road_heading.calibrate`) is asked for at every
map revision where labels read it, and a service session labels every frame as it streams in.
Visiting every landmark at each revision would make a frame's cost grow with the drive, so
:class:`RoadLedger` keeps one row per static landmark with a direction of travel (its
deviation from the road, the road direction, its front/back share and its best score) in
dense arrays, and recomputes a landmark's row only when something it depends on changed:

* the landmark itself (new, re-fused, merged, loaded: the map files it, :meth:`RoadLedger.mark`);
* the frames around its nearest view (the direction of travel there:
  :func:`mapping.labels.road_heading.travel_around`), as read from the map's frame log
  (:meth:`mapping.map.state.FrameLog.take_puts`).

What it hands :func:`~mapping.labels.road_heading.calibrate` is exactly what a pass over every
landmark in id order would give, so the calibration and the labels are the same either way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from mapping.geometry.transforms import yaw_from_rotation
from mapping.labels import road_heading
from mapping.labels.id_rows import IdRows
from mapping.map.landmark import Landmark
from mapping.map.state import FrameLog

__all__ = ["RoadLedger"]


class RoadLedger:
    """The road readings of one map's parked landmarks (module docstring).

    Args:
        frames: the map's frames (read, never changed here).
        landmarks: its landmarks by id (read, never changed here).
        min_observations: inlier observations a static landmark needs to take part.
        front_back: whether to measure each one's front/back share (what the heading prior
            vouches by; nan where not measured).
    """

    def __init__(
        self,
        frames: FrameLog,
        landmarks: Mapping[int, Landmark],
        min_observations: int,
        front_back: bool = True,
    ):
        self._frames, self._landmarks = frames, landmarks
        self._min_observations, self._front_back = min_observations, front_back
        # Per parked landmark with a direction of travel: deviation, snapped, front/back, best score.
        self._rows = IdRows(4)
        self._nearest: dict[int, int] = {}  # id → nearest view, of each parked landmark
        self._near_frame: dict[int, set[int]] = {}  # nearest view → those ids
        self._dirty: set[int] = set()
        frames.take_puts()  # the frames' journal starts: what is put from now on

    def mark(self, lid: int) -> None:
        """The landmark is new or changed: its row is recomputed before the next reading."""
        self._dirty.add(lid)

    def remove(self, lid: int) -> None:
        """The map no longer holds the landmark."""
        self._dirty.discard(lid)
        self._drop(lid)

    def clear(self) -> None:
        """The map is being rebuilt: every landmark is filed again."""
        self._rows.clear()
        self._nearest.clear()
        self._near_frame.clear()
        self._dirty.clear()
        self._frames.take_puts()  # every landmark is filed again, whatever its frames did

    def headings(
        self, min_landmarks: int, min_posterior: float, min_front_back: float
    ) -> road_heading.RoadHeadings:
        """The drive's road calibration now (:func:`mapping.labels.road_heading.calibrate`)."""
        self._refresh()
        order = np.argsort(self._rows.ids(), kind="stable")
        ids, values = self._rows.ids()[order], self._rows.values()[order]
        deviation, snapped, front_back, best = values.T
        return road_heading.calibrate(
            ids, deviation, snapped, front_back, best, min_landmarks, min_posterior,
            min_front_back,
        )  # fmt: skip

    def _refresh(self) -> None:
        """Recomputes the rows whose landmark, or frames around its nearest view, changed."""
        put = self._frames.take_puts()
        if put is None:  # the frames were rebuilt: every parked landmark's travel may differ
            self._dirty.update(self._nearest)
        else:
            half = road_heading.TRAVEL_HALF_WINDOW
            for index in set(put):
                for frame in range(index - half, index + half + 1):
                    self._dirty.update(self._near_frame.get(frame, ()))
        for lid in self._dirty:
            self._drop(lid)
            lm = self._landmarks.get(lid)
            if lm is not None:
                self._file(lm)
        self._dirty.clear()

    def _file(self, lm: Landmark) -> None:
        """The landmark's row, if it is parked with enough inliers and a direction of travel
        (a parked one without a direction is still indexed by its nearest view)."""
        if lm.status != "static" or lm.n_inliers < self._min_observations or lm.n_obs == 0:
            return
        nearest = road_heading.nearest_view(lm)
        self._nearest[lm.id] = nearest
        self._near_frame.setdefault(nearest, set()).add(lm.id)
        road = road_heading.travel_around(nearest, self._frames)
        if road is None:
            return
        snapped, deviation = road_heading.snap_to_road(float(yaw_from_rotation(lm.R)), road)
        front_back = road_heading.front_back_share(lm) if self._front_back else math.nan
        self._rows.set(lm.id, deviation, snapped, front_back, lm.best_score)

    def _drop(self, lid: int) -> None:
        """Drops the landmark's row and its place in the nearest-view index."""
        nearest = self._nearest.pop(lid, None)
        if nearest is not None:
            ids = self._near_frame[nearest]
            ids.discard(lid)
            if not ids:
                del self._near_frame[nearest]
        self._rows.remove(lid)
