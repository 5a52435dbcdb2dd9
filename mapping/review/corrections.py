"""A person's corrections of a drive's labels: what each one says, checked, as data.

A correction is one operation on one car (or on a frame range), made by a reviewer who saw
the labels at some revision. The map never changes for it: :mod:`mapping.review.review`
applies the corrections, in order, over the machine's labels. So a correction holds when the
map moves on (new frames, a re-run with a newer model) and undoing one is dropping it.

Each correction keeps an *anchor*: the world box of the car it changed, as the reviewer saw it
(:class:`WorldBox`). A re-run renumbers the machine's landmarks; the anchor re-attaches the
correction to the new landmark that overlaps it in the world (:mod:`mapping.review.review`).

Boxes come in as KITTI camera-frame boxes of one frame (:class:`CameraBox`, as in the
Detection wire form); the review keeps them in the world frame through that frame's pose.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from mapping.geometry.boxes import box_from_world, box_to_world, float3

__all__ = [
    "HUMAN_ID_BASE",
    "MOTIONS",
    "OPS",
    "CameraBox",
    "Correction",
    "CorrectionError",
    "WorldBox",
    "parse_fields",
]

OPS = (
    "set_box", "add", "delete", "merge", "split", "set_motion", "trim", "hide", "mark_reviewed",
)  # fmt: skip
MOTIONS = ("parked", "moving")
# Cars a person made (add, the later part of a split) have ids from here on: machine landmark
# ids count up from 0 and never get there.
HUMAN_ID_BASE = 1_000_000_000

# The fields each op takes besides ``revision`` and ``reviewer`` (required, optional).
_FIELDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "set_box": (("landmark", "frame", "box"), ()),
    "add": (("frame", "box"), ("motion",)),
    "delete": (("landmark",), ()),
    "merge": (("landmarks",), ()),
    "split": (("landmark", "frame"), ()),
    "set_motion": (("landmark", "motion"), ()),
    "trim": (("landmark", "frames"), ()),
    "hide": (("landmark", "frames"), ()),
    "mark_reviewed": (("frames",), ()),
}


class CorrectionError(ValueError):
    """A correction that cannot be taken; ``field`` names the offending input."""

    def __init__(self, message: str, field: str):
        super().__init__(message)
        self.message = message
        self.field = field


@dataclass(frozen=True)
class CameraBox:
    """A KITTI 3D box in one frame's camera: (h, w, l) metres, bottom centre, heading."""

    dims: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float

    def as_dict(self) -> dict[str, Any]:
        return {"dims": list(self.dims), "location": list(self.location),
                "rotation_y": self.rotation_y}  # fmt: skip

    @classmethod
    def from_dict(cls, data: Any, where: str = "box") -> CameraBox:
        if not isinstance(data, Mapping):
            raise CorrectionError("expected an object with dims, location, rotation_y", where)
        for key in data:
            if key not in ("dims", "location", "rotation_y"):
                raise CorrectionError("unknown field (expected dims, location, rotation_y)",
                                      f"{where}.{key}")  # fmt: skip
        dims = _vector(data, "dims", where)
        if min(dims) <= 0 or max(dims) > 30:
            raise CorrectionError("expected sizes in (0, 30] metres", f"{where}.dims")
        location = _vector(data, "location", where)
        if location[2] <= 0:
            raise CorrectionError("expected a box in front of the camera (z > 0)",
                                  f"{where}.location")  # fmt: skip
        rotation_y = _number(data.get("rotation_y"), f"{where}.rotation_y")
        return cls(dims, location, rotation_y)

    def to_world(self, T_world_cam: np.ndarray) -> WorldBox:
        loc, R = box_to_world(T_world_cam, np.array([self.location]), np.array([self.rotation_y]))
        return WorldBox(np.asarray(loc[0]), np.asarray(R[0]), np.array(self.dims))


@dataclass(frozen=True, eq=False)
class WorldBox:
    """A car's box in the world frame: bottom centre (3,), orientation (3, 3), (h, w, l)."""

    location: np.ndarray
    R: np.ndarray
    dims: np.ndarray

    def in_camera(self, T_world_cam: np.ndarray) -> CameraBox:
        loc, ry = box_from_world(T_world_cam, self.location[None], self.R[None])
        return CameraBox(float3(self.dims), float3(loc[0]), float(np.asarray(ry).ravel()[0]))

    def as_dict(self) -> dict[str, Any]:
        return {"location": self.location.tolist(), "R": self.R.ravel().tolist(),
                "dims": self.dims.tolist()}  # fmt: skip

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> WorldBox:
        return cls(
            np.asarray(data["location"], dtype=np.float64).reshape(3),
            np.asarray(data["R"], dtype=np.float64).reshape(3, 3),
            np.asarray(data["dims"], dtype=np.float64).reshape(3),
        )


@dataclass(frozen=True)
class Correction:
    """One stored correction.

    Attributes:
        id: its id ("c" and its sequence number).
        seq: its place in the session's order (1, 2, …).
        op: one of :data:`OPS`.
        fields: the op's own fields, checked (:func:`parse_fields`).
        reviewer: who made it.
        revision: the session revision the reviewer saw when making it.
        committed: the session revision it made (0: not committed yet).
        landmark: the car it changed or made (None: ``mark_reviewed``).
        anchors: the world box of each car it names (a merge names two) when it was made,
            as (frame, box), to re-attach it.
        created: Unix time.
    """

    id: str
    seq: int
    op: str
    fields: dict[str, Any]
    reviewer: str
    revision: int
    committed: int = 0
    landmark: int | None = None
    anchors: tuple[tuple[int, WorldBox], ...] = ()
    created: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def box(self) -> CameraBox | None:
        data = self.fields.get("box")
        return None if data is None else CameraBox.from_dict(data)

    def with_(self, **changes: Any) -> Correction:
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (the stored form)."""
        anchors = [{"frame": frame, **box.as_dict()} for frame, box in self.anchors]
        return {"id": self.id, "seq": self.seq, "op": self.op, "fields": self.fields,
                "reviewer": self.reviewer, "revision": self.revision, "committed": self.committed,
                "landmark": self.landmark, "anchors": anchors, "created": self.created}  # fmt: skip

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Correction:
        return cls(
            id=str(data["id"]),
            seq=int(data["seq"]),
            op=str(data["op"]),
            fields=dict(data["fields"]),
            reviewer=str(data["reviewer"]),
            revision=int(data["revision"]),
            committed=int(data.get("committed", 0)),
            landmark=None if data.get("landmark") is None else int(data["landmark"]),
            anchors=tuple(
                (int(a["frame"]), WorldBox.from_dict(a)) for a in data.get("anchors", ())
            ),
            created=float(data.get("created", 0.0)),
        )


def parse_fields(op: str, body: Mapping[str, Any]) -> dict[str, Any]:
    """The op's own fields of a request ``body`` (``revision`` and ``reviewer`` aside),
    checked and normalised (ints, float lists).

    Raises:
        CorrectionError: an unknown op, a missing, unknown or malformed field (named).
    """
    if op not in _FIELDS:
        raise CorrectionError(f"unknown op {op!r} (expected one of {', '.join(OPS)})", "op")
    required, optional = _FIELDS[op]
    for key in body:
        if key not in required + optional + ("op", "revision", "reviewer"):
            raise CorrectionError(f"unknown field for {op}", key)
    out: dict[str, Any] = {}
    for key in required:
        if body.get(key) is None:
            raise CorrectionError(f"{op} needs {key}", key)
    for key in required + optional:
        if body.get(key) is None:
            continue
        value = body[key]
        if key in ("landmark", "frame"):
            out[key] = _index(value, key)
        elif key == "box":
            out[key] = CameraBox.from_dict(value).as_dict()
        elif key == "motion":
            if value not in MOTIONS:
                raise CorrectionError(f"expected one of {', '.join(MOTIONS)}", key)
            out[key] = value
        elif key in ("landmarks", "frames"):
            if not isinstance(value, list | tuple) or len(value) != 2:
                raise CorrectionError("expected two integers", key)
            pair = [_index(v, f"{key}[{i}]") for i, v in enumerate(value)]
            if key == "landmarks" and pair[0] == pair[1]:
                raise CorrectionError("expected two different landmarks", key)
            if key == "frames" and pair[0] > pair[1]:
                raise CorrectionError("expected first ≤ last", key)
            out[key] = pair
    if op == "add":
        out.setdefault("motion", "parked")
    return out


def _index(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise CorrectionError("expected an integer ≥ 0", where)
    return int(value)


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CorrectionError("expected a finite number", where)
    return float(value)


def _vector(data: Mapping[str, Any], key: str, where: str) -> tuple[float, float, float]:
    value = data.get(key)
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise CorrectionError("expected three numbers", f"{where}.{key}")
    x, y, z = (_number(v, f"{where}.{key}[{i}]") for i, v in enumerate(value))
    return (x, y, z)
