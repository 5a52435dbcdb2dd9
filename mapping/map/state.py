"""The landmark map's state: the frames it has taken in, its stored parts and their deltas.

A map is stored as three kinds of parts: a small header (format, camera, config, revision, id
counter), one record per frame (``T_world_cam``, digest, the landmark id of each detection)
and one record per landmark (:func:`mapping.map.landmark_record.to_record`, observations included;
a delta's record carries only the observation rows added since the previous delta).
:class:`MapState` gives :class:`mapping.landmark_map.LandmarkMap` its persistence over those
parts: the whole state (:meth:`~MapState.to_state` / :meth:`~MapState.from_state`), what
changed since the last look (:meth:`~MapState.take_delta`), a map rebuilt from its parts
(:meth:`~MapState.from_parts`) and a copy brought up to date (:meth:`~MapState.apply_delta`).
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mapping.geometry.camera import Camera
from mapping.map.config import MapConfig
from mapping.map.landmark import Landmark
from mapping.map.landmark_record import from_record, to_record

__all__ = [
    "STATE_FORMAT",
    "STATE_VERSION",
    "ChangeLog",
    "FrameLog",
    "FrameRecord",
    "FrameUpdate",
    "MapState",
    "check_header",
]

STATE_FORMAT = "selfsup3d.landmark_map"
# 2: a frame record's pose is "T_world_cam" (was "T"); version-1 states still load.
STATE_VERSION = 2
_READABLE_VERSIONS = (1, 2)


@dataclass
class FrameUpdate:
    """What one ``add_frame`` did.

    Attributes:
        index: the frame index.
        revision: the map revision after the call.
        associated: detections assigned to an existing landmark.
        new: detections that started a landmark.
        rejected: detections the map ignored (score, class, non-finite values).
        landmark_ids: per input detection, the landmark it went to (None if rejected).
        replaced: the frame had been added before and was replaced.
        changed: False when the input was identical to the stored frame (nothing done).
    """

    index: int
    revision: int
    associated: int = 0
    new: int = 0
    rejected: int = 0
    landmark_ids: list[int | None] = field(default_factory=list)
    replaced: bool = False
    changed: bool = True


@dataclass
class FrameRecord:
    """One added frame: its pose, the digest of its input and what adding it did.

    Attributes:
        T_world_cam: (4, 4) pose of the reference camera (stored as its top 3×4 rows,
            row-major, under ``"T_world_cam"``).
        digest: hash of the input (pose, detections, whether an image came with them).
        update: the :class:`FrameUpdate`, its landmark ids kept current through merges.
    """

    T_world_cam: np.ndarray
    digest: str
    update: FrameUpdate

    def as_dict(self, index: int) -> dict:
        u = self.update
        return {
            "index": index,
            "T_world_cam": self.T_world_cam[:3].ravel().tolist(),
            "digest": self.digest,
            "associated": u.associated,
            "new": u.new,
            "rejected": u.rejected,
            "landmark_ids": list(u.landmark_ids),
        }

    @classmethod
    def from_dict(cls, data: dict, revision: int) -> tuple[int, FrameRecord]:
        """(index, record) of a frame dict of :meth:`as_dict` (or of a version-1 state, whose
        pose is ``"T"``)."""
        T_world_cam = np.eye(4)
        values = data["T_world_cam"] if "T_world_cam" in data else data["T"]
        T_world_cam[:3] = np.asarray(values, dtype=np.float64).reshape(3, 4)
        index = int(data["index"])
        update = FrameUpdate(
            index, revision, data["associated"], data["new"], data["rejected"],
            list(data["landmark_ids"]),
        )  # fmt: skip
        return index, cls(T_world_cam, data["digest"], update)


class FrameLog:
    """The frames a map has taken in, by index (kept sorted for range counts)."""

    def __init__(self) -> None:
        self._records: dict[int, FrameRecord] = {}
        self._sorted: list[int] = []  # the keys of _records, ascending

    def __contains__(self, index: int) -> bool:
        return index in self._records

    def __len__(self) -> int:
        return len(self._records)

    def get(self, index: int) -> FrameRecord | None:
        return self._records.get(index)

    def __getitem__(self, index: int) -> FrameRecord:
        return self._records[index]

    def T_world_cam(self, index: int) -> np.ndarray:
        """(4, 4) ``T_world_cam`` of an added frame."""
        return self._records[index].T_world_cam

    def put(self, index: int, record: FrameRecord) -> None:
        if index not in self._records:
            bisect.insort(self._sorted, index)
        self._records[index] = record

    def clear(self) -> None:
        self._records.clear()
        self._sorted.clear()

    def indices(self) -> list[int]:
        """Indices of the frames, ascending."""
        return list(self._sorted)

    def added_between(self, first: int, last: int) -> int:
        """How many frames with index in [first, last] have been added."""
        f = self._sorted
        return bisect.bisect_right(f, last) - bisect.bisect_left(f, first)

    def span_between(self, first: int, last: int) -> tuple[int, int] | None:
        """(lowest, highest) index added within [first, last] (None: none added there)."""
        f = self._sorted
        lo, hi = bisect.bisect_left(f, first), bisect.bisect_right(f, last)
        return (f[lo], f[hi - 1]) if hi > lo else None


class ChangeLog:
    """What changed since the last :meth:`MapState.take_delta`: frames, landmarks, deletions."""

    def __init__(self) -> None:
        self.frames: set[int] = set()
        self.landmarks: set[int] = set()
        self.deleted: set[int] = set()

    def landmark_deleted(self, lid: int) -> None:
        self.landmarks.discard(lid)
        self.deleted.add(lid)

    def clear(self) -> None:
        self.frames.clear()
        self.landmarks.clear()
        self.deleted.clear()


def check_header(header: dict) -> dict:
    """``header`` itself, once it is known to be a landmark-map header of a version this code
    reads (:data:`STATE_VERSION` or an older one).

    Raises:
        ValueError: another format, or an unsupported version.
    """
    if header.get("format") != STATE_FORMAT or header.get("version") not in _READABLE_VERSIONS:
        raise ValueError(
            f"state: expected format {STATE_FORMAT!r} version {STATE_VERSION} (or older), got "
            f"{header.get('format')!r} version {header.get('version')!r}"
        )
    return header


class MapState:
    """Persistence of a landmark map over its parts (a base of
    :class:`~mapping.landmark_map.LandmarkMap`, whose attributes below it reads and writes).

    The host keeps its landmarks' indexes (neighbours, established scores) in step through
    :meth:`_put_landmark`, :meth:`_forget_landmark` and :meth:`_clear_landmarks`.
    """

    camera: Camera
    config: MapConfig
    revision: int
    _next_id: int
    _frames: FrameLog
    _landmarks: dict[int, Landmark]
    _changes: ChangeLog

    def _put_landmark(self, lm: Landmark) -> None:
        raise NotImplementedError  # the host's: store and index ``lm``

    def _forget_landmark(self, lid: int) -> None:
        raise NotImplementedError  # the host's: drop ``lid`` (if held) and its index entry

    def _clear_landmarks(self) -> None:
        raise NotImplementedError  # the host's: drop every landmark and the index

    def to_state(self) -> dict:
        """The complete map state, JSON-serialisable (arrays as base64)."""
        return {
            **self._header(),
            "frames": [self._frames[i].as_dict(i) for i in self._frames.indices()],
            "landmarks": [to_record(self._landmarks[i]) for i in sorted(self._landmarks)],
        }

    @classmethod
    def from_state(cls, state: dict):
        """Rebuilds a map from :meth:`to_state`; the result behaves identically.

        Raises:
            ValueError: not a landmark-map state, or an unsupported version.
        """
        check_header(state)
        return cls.from_parts(state, state["frames"], state["landmarks"])

    def take_delta(self, full: bool = False) -> dict:
        """What changed since the previous call (or since construction), then forgets it.

        Upserting ``frames`` and ``landmarks`` by key, deleting ``deleted_landmarks`` and
        replacing the header — delta after delta, in order — keeps a copy whose
        :meth:`from_parts` equals this map (``to_state()`` identical). A delta holds only what
        ``add_frame`` touched: the added frame, frames whose assignments a merge rewrote, and
        the landmarks that gained, lost or merged observations — its size does not grow with
        the number of frames or landmarks. Frames are never deleted (a re-added index replaces
        its record). Ids are never reused, so a deleted landmark stays deleted.

        A landmark record carries only the observation rows added since the previous delta
        (``"obs_from": k``: the receiver keeps its first ``k`` rows, see
        :func:`~mapping.map.landmark_record.to_record`), unless its rows were
        removed or reordered (a replaced frame, a merge) or ``full``: then all of them. So
        a landmark tracked for thousands of frames costs each delta its new rows.

        Args:
            full: return every frame and landmark (``"full": True``: the receiver drops
                what it held first), e.g. for a map rebuilt from scratch.

        Returns:
            ``{"header": dict, "frames": [dict], "landmarks": [dict],
            "deleted_landmarks": [int], "full": bool}``, JSON-serialisable.
        """
        changes = self._changes
        frames = self._frames.indices() if full else sorted(changes.frames)
        landmarks = sorted(self._landmarks) if full else sorted(changes.landmarks)
        delta = {
            "header": self._header(),
            "frames": [self._frames[i].as_dict(i) for i in frames],
            "landmarks": [],
            "deleted_landmarks": [] if full else sorted(changes.deleted),
            "full": bool(full),
        }
        for i in landmarks:
            lm = self._landmarks[i]
            delta["landmarks"].append(to_record(lm, 0 if full else lm.obs_stored))
            lm.obs_stored = lm.n_obs
        changes.clear()
        return delta

    @classmethod
    def from_parts(cls, header: dict, frames: Sequence[dict], landmarks: Sequence[dict]):
        """Rebuilds a map from its stored parts (see :meth:`take_delta`).

        Args:
            header: the ``header`` of the latest delta (or a :meth:`to_state` dict).
            frames: every frame record, any order.
            landmarks: every landmark record, any order.

        Raises:
            ValueError: not a landmark-map header, or an unsupported version.
        """
        m = cls(Camera.from_dict(check_header(header)["camera"]),
                MapConfig.from_dict(header["config"]))  # fmt: skip
        m._load(header, frames, landmarks)
        return m

    def _same_config(self, stored: dict) -> bool:
        """Whether a header's config is this map's (a header written before the config had
        groups holds its flat form)."""
        if stored == self.config.as_dict():
            return True
        try:
            return MapConfig.from_dict(stored) == self.config
        except ValueError:
            return False

    def apply_delta(self, delta: dict) -> None:
        """Brings this map up to date with a later :meth:`take_delta` of another copy.

        For a reader that holds the map at an earlier point of the same history (e.g. a
        worker whose cached map another worker has moved on): applying the deltas of the
        commits it missed, in order, gives the same map as :meth:`from_parts` would.

        Raises:
            ValueError: a bad header, or one of another camera or configuration.
        """
        header = check_header(delta["header"])
        if header["camera"] != self.camera.as_dict() or not self._same_config(header["config"]):
            raise ValueError("delta: camera or config differ from this map's")
        if delta.get("full"):
            self._frames.clear()
            self._clear_landmarks()
        for lid in delta["deleted_landmarks"]:
            self._forget_landmark(int(lid))
        self._load(header, delta["frames"], delta["landmarks"])

    def _load(self, header: dict, frames: Sequence[dict], landmarks: Sequence[dict]) -> None:
        self.revision = int(header["revision"])
        self._next_id = int(header["next_id"])
        for f in frames:
            self._frames.put(*FrameRecord.from_dict(f, self.revision))
        for data in landmarks:
            self._put_landmark(from_record(data, self._landmarks.get(int(data["id"]))))

    def _header(self) -> dict:
        return {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "camera": self.camera.as_dict(),
            "config": self.config.as_dict(),
            "revision": self.revision,
            "next_id": self._next_id,
        }
