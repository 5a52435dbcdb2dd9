"""Rows of numbers by landmark id in one dense array, kept as the map files its landmarks.

A drive's self-calibrations read one figure or a few of every established or parked landmark
at each revision a frame's labels are asked at. :class:`IdRows` holds them so that setting
or removing a landmark's row costs O(1) (the last row fills a hole) and every row is read at
once as arrays, without a pass over the map's landmarks: a frame's cost stays flat in their
number. Used by the score scale (:class:`mapping.labels.score_scale.BestScores`) and the
road's calibration (:class:`mapping.labels.road_ledger.RoadLedger`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["IdRows"]


class IdRows:
    """Rows of ``columns`` floats by landmark id, in no particular order.

    Args:
        columns: the numbers per row.
    """

    def __init__(self, columns: int):
        self._ids = np.zeros(64, np.int64)
        self._values = np.zeros((64, columns))
        self._row: dict[int, int] = {}  # id → row of the arrays

    def __len__(self) -> int:
        return len(self._row)

    def __contains__(self, lid: object) -> bool:
        return lid in self._row

    def set(self, lid: int, *values: float) -> None:
        """The landmark's row (added, or replaced)."""
        k = self._row.get(lid)
        if k is None:
            k = len(self._row)
            if k == len(self._ids):
                self._ids = np.concatenate([self._ids, np.zeros(k, np.int64)])
                self._values = np.concatenate([self._values, np.zeros_like(self._values)])
            self._row[lid] = k
            self._ids[k] = lid
        self._values[k] = values

    def remove(self, lid: int) -> None:
        """Drops the landmark's row (nothing where it has none)."""
        k = self._row.pop(lid, None)
        if k is None:
            return
        last = len(self._row)  # the last row fills the hole
        if k != last:
            moved = int(self._ids[last])
            self._ids[k], self._values[k] = moved, self._values[last]
            self._row[moved] = k

    def clear(self) -> None:
        self._row.clear()

    def ids(self) -> np.ndarray:
        """(N,) a view of the rows' landmark ids."""
        return self._ids[: len(self._row)]

    def values(self) -> np.ndarray:
        """(N, columns) a view of the rows, in the order of :meth:`ids`."""
        return self._values[: len(self._row)]
