"""Which landmarks can take part in a frame: :class:`LandmarkIndex`.

Two indexes of the map's landmarks, kept in step by :class:`~mapping.landmark_map.LandmarkMap`
whenever a landmark is fused, loaded or removed:

* a spatial hash of their anchors (:class:`~mapping.map.association.SpatialHash`): a frame's
  neighbourhood costs the map's density, not its size;
* the frames each moving landmark spans (:class:`~mapping.map.association.SpanIndex`). A moving
  landmark's anchor is where it was last seen, which for a long track is far from where it
  was in the track's early frames; without this index those frames' labels (and a late
  frame's association) would leave it out.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from mapping.map.association import SpanIndex, SpatialHash
from mapping.map.landmark import Landmark

__all__ = ["BEHIND_MARGIN", "LandmarkIndex"]

BEHIND_MARGIN = 10.0  # metres behind the camera a landmark's anchor may be and still count


class LandmarkIndex:
    """The landmarks near a frame, by position and, for moving ones, by frame.

    Args:
        hash_cell: metres: cell size of the spatial hash.
        max_range: metres: landmarks further from the camera take no part.
        reach: frames beyond its first and last observation in which a moving landmark may
            still be labelled.
    """

    def __init__(self, hash_cell: float, max_range: float, reach: int):
        self.hash_cell, self.max_range, self.reach = hash_cell, max_range, reach
        self._hash = SpatialHash(hash_cell)
        self._tracks = SpanIndex()

    def file(self, lm: Landmark) -> None:
        """Files ``lm`` (just fused or loaded) at its anchor, and over its frames while it is
        moving."""
        self._hash.insert(lm.id, lm.anchor)
        frames = lm.observed_frames
        if lm.status == "moving" and len(frames):
            self._tracks.insert(lm.id, int(frames[0]) - self.reach, int(frames[-1]) + self.reach)
        else:
            self._tracks.remove(lm.id)

    def remove(self, lid: int) -> None:
        self._hash.remove(lid)
        self._tracks.remove(lid)

    def clear(self) -> None:
        self._hash = SpatialHash(self.hash_cell)
        self._tracks = SpanIndex()

    def near(self, point: np.ndarray, radius: float) -> list[int]:
        """Ids whose anchor may lie within ``radius`` of ``point`` (a superset, sorted)."""
        return self._hash.query(point, radius)

    def in_frame(
        self,
        index: int,
        T_world_cam: np.ndarray,
        cam_world: np.ndarray,
        landmarks: Mapping[int, Landmark],
    ) -> list[int]:
        """Landmarks that can take part in frame ``index``: near the camera and not behind
        it (with a margin of ``BEHIND_MARGIN`` metres for the extent of a car and one frame
        of its motion), then the moving ones whose frames hold ``index``, in id order."""
        ids = self._hash.query(cam_world, self.max_range + 10.0)
        if ids:
            anchors = np.array([landmarks[i].anchor for i in ids])
            depth = (anchors - T_world_cam[:3, 3]) @ T_world_cam[:3, 2]  # along the optical axis
            ids = [i for i, z in zip(ids, depth.tolist(), strict=True) if z > -BEHIND_MARGIN]
        tracks = self._tracks.query(index)
        if not tracks:
            return ids
        found = set(ids)
        return ids + [lid for lid in tracks if lid not in found]
