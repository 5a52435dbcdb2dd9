"""Which landmarks can take part in a frame: :class:`LandmarkIndex`.

Two indexes of the map's landmarks, kept in step by :class:`~mapping.landmark_map.LandmarkMap`
whenever a landmark is fused, loaded or removed:

* their anchors in a k-d tree (:class:`AnchorIndex`, SciPy's ``cKDTree``): a frame's
  neighbourhood costs the map's density, not its size;
* the frames each moving landmark spans (:class:`SpanIndex`). A moving
  landmark's anchor is where it was last seen, which for a long track is far from where it
  was in the track's early frames; without this index those frames' labels (and a late
  frame's association) would leave it out.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from scipy.spatial import cKDTree

from mapping.map.landmark import Landmark

__all__ = ["BEHIND_MARGIN", "AnchorIndex", "LandmarkIndex", "SpanIndex"]

BEHIND_MARGIN = 10.0  # metres behind the camera a landmark's anchor may be and still count


class AnchorIndex:
    """Ids by position: the exact radius query of SciPy's ``cKDTree``, kept up to date as
    positions move.

    The tree holds a snapshot; ids filed or moved since are *pending* and checked one by one
    (one vectorised distance) until they are more than ``rebuild_share`` of the ids (and at
    least ``min_pending``), when the tree is built again. A map re-files the few landmarks
    each frame observes, so a tree is built every few dozen frames, for O(N log N).
    """

    def __init__(self, rebuild_share: float = 0.05, min_pending: int = 64):
        self.rebuild_share, self.min_pending = rebuild_share, min_pending
        self._where: dict[int, np.ndarray] = {}  # id → its position now
        self._tree: cKDTree | None = None
        self._tree_ids = np.zeros(0, dtype=np.int64)
        self._tree_row: dict[int, int] = {}  # id → its row in the tree
        # (rows of the tree,) whether the row still stands for its id: False once the id
        # is removed or moved (then pending).
        self._tree_live = np.zeros(0, dtype=bool)
        self._pending: dict[int, int] = {}  # id → its row in _pending_pos
        self._pending_ids: list[int] = []
        self._pending_pos = np.zeros((16, 3))

    def __len__(self) -> int:
        return len(self._where)

    def insert(self, item: int, position: np.ndarray) -> None:
        """Adds ``item`` at ``position`` (3,), or moves it there."""
        position = np.array(position, dtype=np.float64)
        self._where[item] = position
        row = self._pending.get(item)
        if row is None:
            self._retire(item)
            row = len(self._pending_ids)
            if row == len(self._pending_pos):
                self._pending_pos = np.vstack([self._pending_pos, np.zeros_like(self._pending_pos)])
            self._pending[item] = row
            self._pending_ids.append(item)
        self._pending_pos[row] = position
        if len(self._pending) > max(self.min_pending, self.rebuild_share * len(self._where)):
            self._rebuild()

    def remove(self, item: int) -> None:
        """Removes ``item`` (no error if absent)."""
        if self._where.pop(item, None) is None:
            return
        self._retire(item)
        row = self._pending.pop(item, None)
        if row is not None:  # the last pending row takes its place
            last = self._pending_ids.pop()
            if last != item:
                self._pending_ids[row] = last
                self._pending[last] = row
                self._pending_pos[row] = self._pending_pos[len(self._pending_ids)]

    def _retire(self, item: int) -> None:
        """Marks the tree's row of ``item`` (if any) as no longer standing for it."""
        row = self._tree_row.pop(item, None)
        if row is not None:
            self._tree_live[row] = False

    def query(self, center: np.ndarray, radius: float) -> list[int]:
        """The ids within ``radius`` of ``center``, sorted (so that the result does not depend
        on the order of earlier inserts: a map rebuilt from its stored state associates
        exactly like the one that was stored)."""
        return self.query_positions(center, radius)[0].tolist()

    def query_positions(self, center: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """(ids (K,) int64 sorted, their positions (K, 3)) within ``radius`` of ``center``
        (see :meth:`query`); the positions are the ones filed, value for value."""
        ids, positions = [], []
        if self._tree is not None:
            rows = np.array(self._tree.query_ball_point(center, radius, return_sorted=False),
                            dtype=np.intp)  # fmt: skip
            rows = rows[self._tree_live[rows]]
            ids.append(self._tree_ids[rows])
            positions.append(self._tree.data[rows])
        n = len(self._pending_ids)
        if n:
            d = self._pending_pos[:n] - center
            near = np.flatnonzero(np.einsum("ij,ij->i", d, d) <= radius * radius)
            ids.append(np.array(self._pending_ids, dtype=np.int64)[near])
            positions.append(self._pending_pos[near])
        if not ids:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        found, where = np.concatenate(ids), np.concatenate(positions)
        order = np.argsort(found, kind="stable")
        return found[order], where[order]

    def _rebuild(self) -> None:
        ids = sorted(self._where)
        self._tree_ids = np.array(ids, dtype=np.int64)
        self._tree_row = {item: row for row, item in enumerate(ids)}
        self._tree_live = np.ones(len(ids), dtype=bool)
        self._tree = cKDTree(np.array([self._where[i] for i in ids])) if ids else None
        self._pending.clear()
        self._pending_ids.clear()


class SpanIndex:
    """Ids by the frames they span (``[first, last]``, both included), bucketed in blocks of
    ``block`` frames: a query for one frame reads one block, not every span."""

    def __init__(self, block: int = 64):
        if block < 1:
            raise ValueError(f"block: expected ≥ 1, got {block}")
        self.block = int(block)
        self._blocks: dict[int, set[int]] = {}
        self._spans: dict[int, tuple[int, int]] = {}

    def __len__(self) -> int:
        return len(self._spans)

    def _range(self, span: tuple[int, int] | None) -> range:
        return range(0) if span is None else range(span[0] // self.block, span[1] // self.block + 1)

    def insert(self, item: int, first: int, last: int) -> None:
        """Adds ``item`` over frames ``first..last``, or moves it there (a track that grows
        by a frame touches at most the one block it grows into)."""
        span = (int(first), int(last))
        old = self._range(self._spans.get(item))
        self._spans[item] = span
        new = self._range(span)
        self._leave(item, (b for b in old if b not in new))
        for b in new:
            if b not in old:
                self._blocks.setdefault(b, set()).add(item)

    def remove(self, item: int) -> None:
        """Removes ``item`` (no error if absent)."""
        self._leave(item, self._range(self._spans.pop(item, None)))

    def _leave(self, item: int, blocks: Iterable[int]) -> None:
        for b in blocks:
            block = self._blocks[b]
            block.discard(item)
            if not block:
                del self._blocks[b]

    def query(self, frame: int) -> list[int]:
        """The items whose span holds ``frame``, sorted."""
        spans = self._spans
        items = self._blocks.get(int(frame) // self.block, ())
        return sorted(i for i in items if spans[i][0] <= frame <= spans[i][1])


class LandmarkIndex:
    """The landmarks near a frame, by position and, for moving ones, by frame.

    Args:
        max_range: metres: landmarks further from the camera take no part.
        reach: frames beyond its first and last observation in which a moving landmark may
            still be labelled.
    """

    def __init__(self, max_range: float, reach: int):
        self.max_range, self.reach = max_range, reach
        self._anchors = AnchorIndex()
        self._tracks = SpanIndex()

    def file(self, lm: Landmark) -> None:
        """Files ``lm`` (just fused or loaded) at its anchor, and over its frames while it is
        moving."""
        self._anchors.insert(lm.id, lm.anchor)
        frames = lm.observed_frames
        if lm.status == "moving" and len(frames):
            self._tracks.insert(lm.id, int(frames[0]) - self.reach, int(frames[-1]) + self.reach)
        else:
            self._tracks.remove(lm.id)

    def remove(self, lid: int) -> None:
        self._anchors.remove(lid)
        self._tracks.remove(lid)

    def clear(self) -> None:
        self._anchors = AnchorIndex()
        self._tracks = SpanIndex()

    def near(self, point: np.ndarray, radius: float) -> list[int]:
        """Ids whose anchor lies within ``radius`` of ``point``, sorted."""
        return self._anchors.query(point, radius)

    def in_frame(self, index: int, T_world_cam: np.ndarray, cam_world: np.ndarray) -> list[int]:
        """Landmarks that can take part in frame ``index``: near the camera and not behind
        it (with a margin of ``BEHIND_MARGIN`` metres for the extent of a car and one frame
        of its motion), then the moving ones whose frames hold ``index``, in id order."""
        found_ids, anchors = self._anchors.query_positions(cam_world, self.max_range + 10.0)
        ids: list[int] = []
        if len(found_ids):
            depth = (anchors - T_world_cam[:3, 3]) @ T_world_cam[:3, 2]  # along the optical axis
            ids = found_ids[depth > -BEHIND_MARGIN].tolist()
        tracks = self._tracks.query(index)
        if not tracks:
            return ids
        found = set(ids)
        return ids + [lid for lid in tracks if lid not in found]
