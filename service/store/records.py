"""The store's record types, errors and a JSON state's encoding (no database here)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from mapping.map.delta import decode_part, encode_part

__all__ = [
    "BlobMissing",
    "FrameRecord",
    "NotFound",
    "SessionRecord",
    "VersionConflict",
    "decode_state",
    "encode_state",
]


class VersionConflict(RuntimeError):
    """The session changed between reading its state and committing an update."""


class BlobMissing(RuntimeError):
    """A frame to commit names an image blob that is not on disk (a session deletion removed
    it meanwhile): write the bytes again and retry. ``sha`` is the blob."""

    def __init__(self, sha: str):
        super().__init__(f"blob {sha} is missing")
        self.sha = sha


class NotFound(KeyError):
    """No such row (the caller maps it to its own domain error)."""


# A JSON state (e.g. ``LandmarkMap.to_state()``) as compact zlib-compressed JSON bytes, and
# back. The store writes none: the map's parts are the map's own bytes (``mapping.map.delta``,
# this encoding), kept as they are. For tools and tests that read stored rows, and stores of
# before the map was split into parts (a whole state per session).
encode_state = encode_part
decode_state = decode_part


@dataclass(frozen=True)
class SessionRecord:
    """One row of ``sessions`` (map not included; see :meth:`Store.load_map_parts`)."""

    id: str
    tenant: str
    name: str
    kind: str
    status: str
    camera: dict[str, Any]
    options: dict[str, Any]
    created: float
    updated: float
    version: int
    map_revision: int
    frames_expected: int | None
    job: dict[str, Any] | None
    error: str | None
    frame_count: int


@dataclass(frozen=True)
class FrameRecord:
    """One row of ``frames``."""

    session_id: str
    index: int
    timestamp: float
    T_world_cam: list[float]  # 16 numbers, row-major (4, 4): the frame's one stored pose
    image_sha: str | None
    image_ext: str | None
    detections: list[dict[str, Any]]
    source: str
    model_version: str | None
    request_hash: str
    created: float
