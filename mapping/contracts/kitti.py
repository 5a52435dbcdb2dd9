"""Readers and writers for the KITTI formats the project consumes and produces.

* Object labels (``label_2/NNNNNN.txt``): 15 fields per line, an optional 16th = score.
* Object calib (``calib/NNNNNN.txt``): ``P0..P3``, ``R0_rect``, ``Tr_velo_to_cam``, ... lines.
* Odometry ``calib.txt`` (``P0: ...`` .. ``P3: ...``, ``Tr: ...``) and ``poses.txt``
  (12 numbers a line: row-major ``[R | t]`` of ``T_world_cam``, camera 0 = the reference frame).
* Tracking labels (``label_02/NNNN.txt``): ``frame track_id`` + the 15 object fields.

Every reader raises :class:`KittiFormatError` naming the file, the line and the field of the
first malformed entry. All 3D quantities are in the reference camera frame (see
:mod:`mapping.geometry`); 2D boxes are in camera-2 pixels.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.transforms import is_rigid

__all__ = [
    "OBJECT_FIELDS",
    "KittiFormatError",
    "format_object_line",
    "parse_object_line",
    "read_calib_file",
    "read_object_labels",
    "read_poses",
    "read_projection",
    "read_times",
    "read_tracking_labels",
    "write_calib_file",
    "write_object_labels",
    "write_poses",
    "write_tracking_labels",
]

OBJECT_FIELDS = (
    "type",
    "truncated",
    "occluded",
    "alpha",
    "bbox_x1",
    "bbox_y1",
    "bbox_x2",
    "bbox_y2",
    "h",
    "w",
    "l",
    "x",
    "y",
    "z",
    "rotation_y",
    "score",
)


class KittiFormatError(ValueError):
    """A malformed KITTI file; the message names file, line (1-based) and field."""

    def __init__(self, path: str | os.PathLike | None, line: int | None, field: str, why: str):
        self.path, self.line, self.field = (str(path) if path else None), line, field
        where = f"{self.path or '<input>'}" + (f":{line}" if line is not None else "")
        super().__init__(f"{where}: field {field!r}: {why}")


def _float(token: str, path: str | os.PathLike | None, line: int | None, field: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise KittiFormatError(path, line, field, f"not a number: {token!r}") from None
    if not math.isfinite(value):
        raise KittiFormatError(path, line, field, f"not finite: {token!r}")
    return value


def parse_object_line(
    text: str, path: str | os.PathLike | None = None, line: int | None = None
) -> Detection:
    """Parses one object line (15 or 16 fields) into a :class:`Detection`."""
    tokens = text.split()
    if len(tokens) not in (15, 16):
        raise KittiFormatError(
            path, line, "line", f"expected 15 or 16 fields, got {len(tokens)}: {text.strip()!r}"
        )
    v = [_float(t, path, line, OBJECT_FIELDS[i]) for i, t in enumerate(tokens[1:], start=1)]
    occluded = v[1]
    if occluded != int(occluded):
        raise KittiFormatError(path, line, "occluded", f"not an integer: {tokens[2]!r}")
    return Detection(
        type=tokens[0],
        truncated=v[0],
        occluded=int(occluded),
        alpha=v[2],
        bbox=(v[3], v[4], v[5], v[6]),
        dims=(v[7], v[8], v[9]),
        location=(v[10], v[11], v[12]),
        rotation_y=v[13],
        score=v[14] if len(v) == 15 else None,
    )


def format_object_line(det: Detection, with_score: bool | None = None) -> str:
    """One KITTI object line; the score is written when ``with_score`` (default: if present)."""
    with_score = det.score is not None if with_score is None else with_score
    numbers = [det.truncated, det.occluded, det.alpha, *det.bbox, *det.dims, *det.location]
    numbers.append(det.rotation_y)
    parts = [det.type, f"{det.truncated:.2f}", str(int(det.occluded))]
    parts += [f"{x:.6f}" for x in numbers[2:]]
    if with_score:
        parts.append(f"{1.0 if det.score is None else det.score:.6f}")
    return " ".join(parts)


def _lines(path: str | os.PathLike) -> Iterable[tuple[int, str]]:
    with open(path, encoding="utf-8") as f:
        for number, text in enumerate(f, start=1):
            if text.strip():
                yield number, text


def read_object_labels(path: str | os.PathLike) -> list[Detection]:
    """Reads a KITTI object label/result file; a missing file raises FileNotFoundError."""
    return [parse_object_line(text, path, n) for n, text in _lines(path)]


def write_object_labels(
    path: str | os.PathLike, detections: Iterable[Detection], with_score: bool | None = None
) -> None:
    """Writes a KITTI object label file (an empty file for no objects)."""
    lines = [format_object_line(d, with_score) for d in detections]
    Path(path).write_text("".join(line + "\n" for line in lines), encoding="utf-8")


def read_tracking_labels(path: str | os.PathLike) -> dict[int, list[Detection]]:
    """Reads KITTI tracking labels: frame index → objects (``track_id`` set; -1 = DontCare).

    ``truncated`` is the file's truncation level (0, 1, 2), not the object labels' fraction;
    :mod:`mapping.evaluation.kitti_sets` reads it against the KITTI devkit's limits.
    """
    frames: dict[int, list[Detection]] = {}
    for n, text in _lines(path):
        tokens = text.split()
        if len(tokens) not in (17, 18):
            raise KittiFormatError(path, n, "line", f"expected 17 or 18 fields, got {len(tokens)}")
        frame = _float(tokens[0], path, n, "frame")
        track = _float(tokens[1], path, n, "track_id")
        if frame != int(frame) or frame < 0:
            raise KittiFormatError(path, n, "frame", f"not a frame index: {tokens[0]!r}")
        det = parse_object_line(" ".join(tokens[2:]), path, n).with_(track_id=int(track))
        frames.setdefault(int(frame), []).append(det)
    return frames


def write_tracking_labels(
    path: str | os.PathLike,
    frames: dict[int, Sequence[Detection]],
    with_score: bool | None = None,
) -> None:
    """Writes KITTI tracking labels (what :func:`read_tracking_labels` reads): a line per
    object, ``frame track_id`` (−1 without one) and its object fields, by frame."""
    lines = [
        f"{k} {-1 if d.track_id is None else int(d.track_id)} {format_object_line(d, with_score)}"
        for k in sorted(frames)
        for d in frames[k]
    ]
    Path(path).write_text("".join(line + "\n" for line in lines), encoding="utf-8")


def read_calib_file(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Reads a KITTI calib file (object or odometry style): key → flat float64 array.

    Lines look like ``P2: 721.5 0 609.5 ...``; the colon after the key is optional (odometry
    ``calib.txt`` files sometimes omit it).
    """
    calib: dict[str, np.ndarray] = {}
    for n, text in _lines(path):
        key, sep, rest = text.partition(":")
        if not sep:
            key, _, rest = text.strip().partition(" ")
        key = key.strip()
        calib[key] = np.array([_float(t, path, n, key) for t in rest.split()], dtype=np.float64)
    return calib


def write_calib_file(path: str | os.PathLike, calib: dict[str, np.ndarray]) -> None:
    """Writes ``key: v v v`` lines (values in full precision)."""
    lines = [f"{k}: " + " ".join(f"{x:.12e}" for x in np.ravel(v)) for k, v in calib.items()]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def read_projection(path: str | os.PathLike, key: str = "P2") -> np.ndarray:
    """The 3×4 projection ``key`` of a calib file (``P2`` = camera 2, the image camera)."""
    calib = read_calib_file(path)
    if key not in calib:
        raise KittiFormatError(path, None, key, f"missing; keys present: {sorted(calib)}")
    if calib[key].size != 12:
        raise KittiFormatError(path, None, key, f"expected 12 numbers, got {calib[key].size}")
    return calib[key].reshape(3, 4)


def read_poses(path: str | os.PathLike, check_rigid: bool = True) -> np.ndarray:
    """Reads a KITTI odometry poses file: (N, 4, 4) ``T_world_cam`` (camera 0), one per line."""
    poses = []
    for n, text in _lines(path):
        tokens = text.split()
        if len(tokens) != 12:
            raise KittiFormatError(path, n, "pose", f"expected 12 numbers, got {len(tokens)}")
        T = np.eye(4)
        values = [_float(t, path, n, f"pose[{i}]") for i, t in enumerate(tokens)]
        T[:3, :4] = np.array(values).reshape(3, 4)
        if check_rigid and not is_rigid(T, tol=1e-3):
            raise KittiFormatError(path, n, "pose", "not a rigid transform (R not a rotation)")
        poses.append(T)
    return np.array(poses, dtype=np.float64).reshape(-1, 4, 4)


def write_poses(path: str | os.PathLike, T_world_cam: np.ndarray) -> None:
    """Writes (N, 4, 4) poses as KITTI odometry lines (top 3×4, row-major)."""
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    lines = [" ".join(f"{x:.9e}" for x in T[:3].ravel()) for T in T_world_cam]
    Path(path).write_text("".join(line + "\n" for line in lines), encoding="utf-8")


def read_times(path: str | os.PathLike) -> np.ndarray:
    """Reads a KITTI ``times.txt`` (one timestamp in seconds per line) → (N,)."""
    return np.array([_float(t.strip(), path, n, "time") for n, t in _lines(path)])
