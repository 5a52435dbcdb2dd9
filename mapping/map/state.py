"""The landmark map's state: the frames it has taken in, its stored parts and their deltas.

A map is stored in parts (:mod:`mapping.map.delta`): a small header (format, camera, config),
two counters (revision, next landmark id), one part per frame (digest, the landmark id of
each detection; the frame's pose ``T_world_cam`` is its own, stored with it and given apart)
and one part per landmark (its fused fields, and its observation rows: in a delta, only
those added since the previous one). :class:`MapState`, a component of
:class:`mapping.landmark_map.LandmarkMap`, holds the map's data and its persistence: the
whole state as JSON (:meth:`~MapState.to_state`, :meth:`~MapState.load_state`), what changed
since the last look (:meth:`~MapState.take_delta`) and parts taken in, by a copy brought up
to date or a map rebuilt (:meth:`~MapState.apply_delta`).
"""

from __future__ import annotations

import bisect
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from mapping.geometry.camera import Camera
from mapping.map.config import MapConfig
from mapping.map.delta import FramePart, LandmarkPart, MapDelta, decode_part, encode_part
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
    "Pose",
    "Reindex",
    "check_header",
]

STATE_FORMAT = "selfsup3d.landmark_map"
# 2: a frame record's pose is "T_world_cam" (was "T"); version-1 states still load.
STATE_VERSION = 2
_READABLE_VERSIONS = (1, 2)
_POSE_KEYS = ("T_world_cam", "T")  # "T": frame records of version 1

# A frame's pose as given to a load: (4, 4) or its top 3×4 rows, or their 16 or 12 numbers
# row-major (the top 3×4 count).
Pose = np.ndarray | Sequence[float]


def _pose(values: Pose) -> np.ndarray:
    T_world_cam = np.eye(4)
    T_world_cam[:3] = np.asarray(values, dtype=np.float64).reshape(-1)[:12].reshape(3, 4)
    return T_world_cam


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

    def part(self, index: int) -> FramePart:
        """The frame as a delta holds it: :meth:`as_dict` without the pose."""
        u = self.update
        return FramePart(index, encode_part({
            "index": index, "digest": self.digest, "associated": u.associated, "new": u.new,
            "rejected": u.rejected, "landmark_ids": list(u.landmark_ids),
        }))  # fmt: skip

    @classmethod
    def from_dict(
        cls, data: dict, revision: int, pose: Pose | None = None
    ) -> tuple[int, FrameRecord]:
        """(index, record) of a frame dict of :meth:`as_dict` (or of a version-1 state, whose
        pose is ``"T"``), or of a :meth:`part`'s record with its ``pose`` given.

        Raises:
            ValueError: no pose (none given, none in ``data``).
        """
        index = int(data["index"])
        if pose is None:
            pose = next((data[k] for k in _POSE_KEYS if k in data), None)
            if pose is None:
                raise ValueError(f"frame {index}: no pose (T_world_cam) given for it")
        update = FrameUpdate(
            index, revision, data["associated"], data["new"], data["rejected"],
            list(data["landmark_ids"]),
        )  # fmt: skip
        return index, cls(_pose(pose), data["digest"], update)

    @classmethod
    def from_part(cls, part: FramePart, revision: int, pose: Pose | None) -> FrameRecord:
        """Inverse of :meth:`part`, with the frame's pose (None: a record that holds its own,
        as stores kept some before the pose was stored once)."""
        data = decode_part(part.record)
        data["index"] = part.index
        return cls.from_dict(data, revision, pose)[1]


class FrameLog:
    """The frames a map has taken in, by index (kept sorted for range counts), and, once a
    reader asks (:meth:`take_puts`), the order they came in since it last asked."""

    def __init__(self) -> None:
        self._records: dict[int, FrameRecord] = {}
        self._sorted: list[int] = []  # the keys of _records, ascending
        self._puts: list[int] | None = None  # indices put since take_puts (None: not asked)
        self._cleared = False  # cleared since take_puts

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
        if self._puts is not None:
            self._puts.append(index)
            if len(self._puts) > max(1024, len(self._records)):  # unread for long: as cleared
                self._puts, self._cleared = [], True

    def clear(self) -> None:
        self._records.clear()
        self._sorted.clear()
        if self._puts is not None:
            self._puts, self._cleared = [], True

    def take_puts(self) -> list[int] | None:
        """The indices put (added, or replaced) since the last call, in order, forgotten here
        once handed over; None where the log was cleared since, or more were put than it holds
        (everything may have changed: reading them all is then as much work).
        The first call starts the journal and answers ``[]``. One reader: a map's
        :class:`mapping.labels.road_ledger.RoadLedger`, which keeps derived data up to date."""
        if self._puts is None:
            self._puts = []
            return []
        puts, self._puts = self._puts, []
        if self._cleared:
            self._cleared = False
            return None
        return puts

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
    :meth:`take_delta`. It knows nothing of the map's indexes: :meth:`load_state` and
    :meth:`apply_delta` return a :class:`Reindex` for the owner to apply.

    Attributes:
        camera, config: the map's camera and settings (written to the header); fixed for
            the map's life (a map of other settings is another map, whose first delta
            carries its header).
        revision: advances with every change of the map.
        next_id: the id of the next new landmark (ids are never reused).
        frames: the frames taken in.
        landmarks: the landmarks by id.
        changes: what changed since the last :meth:`take_delta`.
        header_stored: whether the receiver of the deltas holds this map's header (a delta
            has it, or the map was rebuilt from parts that had it): the next delta leaves
            it out.
    """

    def __init__(self, camera: Camera, config: MapConfig) -> None:
        self.camera, self.config = camera, config
        self.revision = 0
        self.next_id = 0
        self.frames = FrameLog()
        self.landmarks: dict[int, Landmark] = {}
        self.changes = ChangeLog()
        self.header_stored = False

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

    def take_delta(self, full: bool = False) -> MapDelta:
        """What changed since the previous call (or since construction), then forgets it.

        Upserting ``frames`` and ``landmarks`` by key, deleting ``deleted_landmarks`` and
        keeping the latest header and counters — delta after delta, in order — keeps a copy
        whose :meth:`apply_delta` equals this map (``to_state()`` identical). A delta holds
        only what ``add_frame`` touched: the added frame, frames whose assignments a merge
        rewrote, and the landmarks that gained, lost or merged observations — its size does
        not grow with the number of frames or landmarks. Frames are never deleted (a
        re-added index replaces its record). Ids are never reused, so a deleted landmark
        stays deleted. The header is in the first delta (and in a full one) only.

        A landmark part carries only the observation rows added since the previous delta
        (``obs_from`` = ``k``: the receiver keeps its first ``k`` rows), unless its rows were
        removed or reordered (a replaced frame, a merge) or ``full``: then all of them. So
        a landmark tracked for thousands of frames costs each delta its new rows.

        A frame part has no pose: the receiver gets each frame's pose with the frame (the
        ``T_world_cam`` given to ``add_frame``), and gives them back to :meth:`apply_delta`.

        Args:
            full: every frame and landmark, and the header (``full``: the receiver drops
                what it held first), e.g. for a map rebuilt from scratch.
        """
        changes = self.changes
        frames = self.frames.indices() if full else sorted(changes.frames)
        landmarks = sorted(self.landmarks) if full else sorted(changes.landmarks)
        header = None
        if full or not self.header_stored:
            header = encode_part(self.static_header())
            self.header_stored = True
        parts = []
        for i in landmarks:
            lm = self.landmarks[i]
            parts.append(LandmarkPart.of(lm, 0 if full else lm.obs_stored))
            lm.obs_stored = lm.n_obs
        delta = MapDelta(
            revision=self.revision,
            next_id=self.next_id,
            header=header,
            frames=tuple(self.frames[i].part(i) for i in frames),
            landmarks=tuple(parts),
            deleted_landmarks=() if full else tuple(sorted(changes.deleted)),
            full=bool(full),
        )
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

    def apply_delta(self, delta: MapDelta, poses: Mapping[int, Pose]) -> Reindex:
        """Brings this state up to date with a later :meth:`take_delta` of another copy.

        For a reader that holds the map at an earlier point of the same history (e.g. a
        worker whose cached map another worker has moved on): applying the deltas of the
        commits it missed, in order, gives the same map as loading its parts would. A map
        rebuilt from its stored parts applies them as one full delta.

        Args:
            delta: the delta (or the stored parts, ``full``).
            poses: the pose of each frame of ``delta.frames``, by index (a frame record
                that holds its own, as stores kept some before, may be left out).

        Raises:
            ValueError: a bad header, or one of another camera or configuration; a frame
                without a pose; a landmark that continues rows this state lacks.
        """
        if delta.header is not None:
            header = check_header(decode_part(delta.header))
            if header["camera"] != self.camera.as_dict() or not self.same_config(header["config"]):
                raise ValueError("delta: camera or config differ from this map's")
        reindex = Reindex(cleared=delta.full)
        if reindex.cleared:
            self.frames.clear()
            self.landmarks.clear()
        for lid in delta.deleted_landmarks:
            self.landmarks.pop(lid, None)
            reindex.forgotten.append(lid)
        self.revision, self.next_id = int(delta.revision), int(delta.next_id)
        for f in delta.frames:
            self.frames.put(f.index, FrameRecord.from_part(f, self.revision, poses.get(f.index)))
        for part in delta.landmarks:
            lm = part.landmark(self.landmarks.get(part.id))
            self.landmarks[lm.id] = lm
            reindex.put.append(lm)
        return reindex

    def load_state(self, state: dict) -> Reindex:
        """Takes in a :meth:`to_state` dict (its header checked by the caller) over what this
        state holds."""
        self.revision = int(state["revision"])
        self.next_id = int(state["next_id"])
        for f in state["frames"]:
            self.frames.put(*FrameRecord.from_dict(f, self.revision))
        put = []
        for data in state["landmarks"]:
            lm = from_record(data, self.landmarks.get(int(data["id"])))
            self.landmarks[lm.id] = lm
            put.append(lm)
        return Reindex(put=put)

    def static_header(self) -> dict:
        """The header without the counters: what a delta carries when it changed."""
        return {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "camera": self.camera.as_dict(),
            "config": self.config.as_dict(),
        }

    def header(self) -> dict:
        """The header of :meth:`to_state`: :meth:`static_header` and the counters."""
        return {**self.static_header(), "revision": self.revision, "next_id": self.next_id}
