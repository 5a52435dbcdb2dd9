"""The landmark map's state: the frames it has taken in, its stored parts and their deltas.

A map is stored as three kinds of parts: a small header (format, camera, config, revision, id
counter), one record per frame (``T_world_cam``, digest, the landmark id of each detection)
and one record per landmark (:func:`mapping.map.landmark_record.to_record`, observations included;
a delta's record carries only the observation rows added since the previous delta).
:class:`MapState`, a component of :class:`mapping.landmark_map.LandmarkMap`, holds the map's
data and its persistence over those parts: the whole state (:meth:`~MapState.to_state`), what
changed since the last look (:meth:`~MapState.take_delta`), parts taken in
(:meth:`~MapState.load`) and a copy brought up to date (:meth:`~MapState.apply_delta`).
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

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
    "Reindex",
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


@dataclass
class Reindex:
    """What a load or a delta did to the landmarks, for the indexes their owner keeps in step:
    every landmark was dropped first (``cleared``), then ``forgotten`` went, ``put`` came."""

    cleared: bool = False
    forgotten: list[int] = field(default_factory=list)
    put: list[Landmark] = field(default_factory=list)


class MapState:
    """The data of a landmark map and its persistence over parts.

    A component that :class:`~mapping.landmark_map.LandmarkMap` owns: the frames, the
    landmarks by id, the revision, the next landmark id and what changed since the last
    :meth:`take_delta`. It knows nothing of the map's indexes: :meth:`load` and
    :meth:`apply_delta` return a :class:`Reindex` for the owner to apply.

    Attributes:
        camera, config: the map's camera and settings (written to the header).
        revision: advances with every change of the map.
        next_id: the id of the next new landmark (ids are never reused).
        frames: the frames taken in.
        landmarks: the landmarks by id.
        changes: what changed since the last :meth:`take_delta`.
    """

    def __init__(self, camera: Camera, config: MapConfig) -> None:
        self.camera, self.config = camera, config
        self.revision = 0
        self.next_id = 0
        self.frames = FrameLog()
        self.landmarks: dict[int, Landmark] = {}
        self.changes = ChangeLog()

    def new_landmark(self, type_: str) -> Landmark:
        """A landmark with the next id, held (not yet in any delta: it has no observation)."""
        lm = Landmark(self.next_id, type_)
        self.next_id += 1
        self.landmarks[lm.id] = lm
        return lm

    def to_state(self) -> dict:
        """The complete map state, JSON-serialisable (arrays as base64)."""
        return {
            **self.header(),
            "frames": [self.frames[i].as_dict(i) for i in self.frames.indices()],
            "landmarks": [to_record(self.landmarks[i]) for i in sorted(self.landmarks)],
        }

    def take_delta(self, full: bool = False) -> dict:
        """What changed since the previous call (or since construction), then forgets it.

        Upserting ``frames`` and ``landmarks`` by key, deleting ``deleted_landmarks`` and
        replacing the header — delta after delta, in order — keeps a copy whose
        :meth:`load` equals this map (``to_state()`` identical). A delta holds only what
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
        changes = self.changes
        frames = self.frames.indices() if full else sorted(changes.frames)
        landmarks = sorted(self.landmarks) if full else sorted(changes.landmarks)
        delta: dict[str, Any] = {
            "header": self.header(),
            "frames": [self.frames[i].as_dict(i) for i in frames],
            "landmarks": [],
            "deleted_landmarks": [] if full else sorted(changes.deleted),
            "full": bool(full),
        }
        for i in landmarks:
            lm = self.landmarks[i]
            delta["landmarks"].append(to_record(lm, 0 if full else lm.obs_stored))
            lm.obs_stored = lm.n_obs
        changes.clear()
        return delta

    def same_config(self, stored: dict) -> bool:
        """Whether a header's config is this map's (a header written before the config had
        groups holds its flat form)."""
        if stored == self.config.as_dict():
            return True
        try:
            return MapConfig.from_dict(stored) == self.config
        except ValueError:
            return False

    def apply_delta(self, delta: dict) -> Reindex:
        """Brings this state up to date with a later :meth:`take_delta` of another copy.

        For a reader that holds the map at an earlier point of the same history (e.g. a
        worker whose cached map another worker has moved on): applying the deltas of the
        commits it missed, in order, gives the same map as loading its parts would.

        Raises:
            ValueError: a bad header, or one of another camera or configuration.
        """
        header = check_header(delta["header"])
        if header["camera"] != self.camera.as_dict() or not self.same_config(header["config"]):
            raise ValueError("delta: camera or config differ from this map's")
        reindex = Reindex(cleared=bool(delta.get("full")))
        if reindex.cleared:
            self.frames.clear()
            self.landmarks.clear()
        for lid in delta["deleted_landmarks"]:
            self.landmarks.pop(int(lid), None)
            reindex.forgotten.append(int(lid))
        reindex.put = self.load(header, delta["frames"], delta["landmarks"]).put
        return reindex

    def load(self, header: dict, frames: Sequence[dict], landmarks: Sequence[dict]) -> Reindex:
        """Takes in stored parts (see :meth:`take_delta`) over what this state holds."""
        self.revision = int(header["revision"])
        self.next_id = int(header["next_id"])
        for f in frames:
            self.frames.put(*FrameRecord.from_dict(f, self.revision))
        put = []
        for data in landmarks:
            lm = from_record(data, self.landmarks.get(int(data["id"])))
            self.landmarks[lm.id] = lm
            put.append(lm)
        return Reindex(put=put)

    def header(self) -> dict:
        return {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "camera": self.camera.as_dict(),
            "config": self.config.as_dict(),
            "revision": self.revision,
            "next_id": self.next_id,
        }
