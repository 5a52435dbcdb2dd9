"""A map delta, typed: what :meth:`~mapping.map.state.MapState.take_delta` gives a store, and
what the store gives back for the map to rebuild or catch up.

A stored map is made of parts whose bytes are this package's encoding (compact JSON,
zlib-compressed): a store keeps them as they are, by their key, and never looks inside.

* The header (:attr:`MapDelta.header`): format, version, camera and settings, encoded. It is
  in a delta only when it changed: the first delta of a map, a full one.
* The counters (:attr:`MapDelta.revision`, :attr:`MapDelta.next_id`), ints, in every delta.
* One :class:`FramePart` per frame, by index: the frame's record (digest, counts, the landmark
  of each detection) without its pose. The pose is the frame's own: the service stores it
  once, with the frame, and a map is loaded with the poses given apart.
* One :class:`LandmarkPart` per landmark, by id: its fused fields, encoded (``"obs_rows"``:
  how many observation rows it has), and its observation rows from ``obs_from`` on, as an
  array. A store keeps the rows in runs keyed by their first row (``obs_from``) and gives
  them back as bytes (:meth:`LandmarkPart.rows`, :meth:`LandmarkPart.from_stored`).
* The ids of the landmarks deleted (merged away, or left without observations).

The bytes are those the service has stored since the map was split into parts (revision 0006
of its store), so parts written before this module existed load as they are.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from mapping.map.landmark import Landmark
from mapping.map.landmark_record import (
    decode_array,
    from_fields,
    fused_fields,
    obs_width,
    widened,
)

__all__ = [
    "FramePart",
    "LandmarkPart",
    "MapDelta",
    "decode_part",
    "encode_part",
]


def encode_part(data: dict[str, Any]) -> bytes:
    """A part's bytes: compact JSON, zlib-compressed (level 1)."""
    return zlib.compress(json.dumps(data, separators=(",", ":")).encode(), level=1)


def decode_part(data: bytes) -> dict[str, Any]:
    """Inverse of :func:`encode_part`."""
    decoded: dict[str, Any] = json.loads(zlib.decompress(data))  # encoded from such a dict
    return decoded


@dataclass(frozen=True)
class FramePart:
    """One frame of a map delta.

    Attributes:
        index: the frame index.
        record: the frame's record without its pose (:meth:`~mapping.map.state.FrameRecord.part`).
    """

    index: int
    record: bytes


@dataclass(frozen=True, eq=False)
class LandmarkPart:
    """One landmark of a map delta.

    Attributes:
        id: the landmark id.
        fused: its fused fields, encoded (:func:`~mapping.map.landmark_record.fused_fields` and
            ``"obs_rows"``, the number of its observation rows).
        obs: (N, :data:`~mapping.map.observations.N_COLUMNS`) float64, its observation rows
            from ``obs_from`` on.
        obs_from: 0: ``obs`` are all of its rows (replacing those a receiver holds); ``k`` > 0:
            a receiver keeps its first ``k`` rows and appends ``obs``.
    """

    id: int
    fused: bytes
    obs: np.ndarray
    obs_from: int = 0

    @classmethod
    def of(cls, lm: Landmark, obs_from: int = 0) -> LandmarkPart:
        """The part of ``lm`` with its rows from ``obs_from`` on."""
        if not 0 <= obs_from <= lm.n_obs:
            raise ValueError(f"obs_from: expected 0..{lm.n_obs}, got {obs_from}")
        fields = {**fused_fields(lm), "obs_rows": lm.n_obs}
        part = cls(lm.id, encode_part(fields), lm.obs[obs_from:].copy(), int(obs_from))
        object.__setattr__(part, "_fields", fields)
        return part

    @classmethod
    def from_stored(cls, landmark_id: int, fused: bytes, rows: bytes) -> LandmarkPart:
        """The part a store gives back: its ``fused`` bytes, and ``rows``, the bytes of its
        observation rows that the store holds (all of them, or the last ones: those written
        since a reader's version, which continue the rows it holds).

        Also reads fused fields saved with their rows inside (``"obs"``, as the service stored
        parts before revision 0006 of its store), and rows saved narrower than this code's.

        Raises:
            ValueError: rows that do not fit the fused fields (a corrupt part).
        """
        fields = decode_part(fused)
        width = obs_width(fields)
        if "obs_rows" not in fields:  # its rows inside
            obs = decode_array(fields["obs"], "<f8", width)
            obs_from = int(fields.get("obs_from", 0))
        else:
            n, odd = divmod(len(rows), 8 * width)
            obs_from = int(fields["obs_rows"]) - n
            if odd or obs_from < 0:
                raise ValueError(f"landmark {landmark_id}: its stored observation rows are corrupt")
            obs = np.frombuffer(rows, dtype="<f8").reshape(n, width).astype(np.float64)
        part = cls(int(landmark_id), bytes(fused), widened(obs), obs_from)
        object.__setattr__(part, "_fields", fields)
        return part

    def fields(self) -> dict[str, Any]:
        """The fused fields, decoded."""
        fields: dict[str, Any] | None = self.__dict__.get("_fields")
        if fields is None:
            fields = decode_part(self.fused)
            object.__setattr__(self, "_fields", fields)
        return fields

    def rows(self) -> bytes:
        """``obs`` as stored: little-endian float64, row-major."""
        return np.ascontiguousarray(self.obs, dtype="<f8").tobytes()

    def landmark(self, held: Landmark | None = None) -> Landmark:
        """The landmark; ``held``: this landmark as the receiver holds it (needed when
        ``obs_from`` > 0).

        Raises:
            ValueError: ``obs_from`` > 0 and ``held`` lacks those rows.
        """
        return from_fields(self.fields(), self.obs, self.obs_from, held)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LandmarkPart):
            return NotImplemented
        return (
            (self.id, self.fused, self.obs_from, self.obs.shape)
            == (other.id, other.fused, other.obs_from, other.obs.shape)
        ) and self.rows() == other.rows()

    __hash__ = None  # type: ignore[assignment]  # equal by value, and its array is mutable


@dataclass(frozen=True)
class MapDelta:
    """What changed in a map since its previous delta (see
    :meth:`~mapping.map.state.MapState.take_delta`), or all of it (``full``).

    Attributes:
        revision: the map's revision.
        next_id: the id of its next new landmark.
        header: format, version, camera and settings, encoded; None: unchanged since the
            previous delta (a receiver keeps the one it holds).
        frames: the frames added or rewritten, by index, ascending.
        landmarks: the landmarks that changed, by id, ascending.
        deleted_landmarks: ids of the landmarks gone, ascending.
        full: every frame and landmark is in it: a receiver drops what it held first.
    """

    revision: int
    next_id: int
    header: bytes | None = None
    frames: tuple[FramePart, ...] = ()
    landmarks: tuple[LandmarkPart, ...] = ()
    deleted_landmarks: tuple[int, ...] = ()
    full: bool = False
