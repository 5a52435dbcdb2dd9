"""A drive's detections as files: one KITTI object file per frame, or one tracking file.

What ``selfsup3d relabel --detections`` reads, and ``selfsup3d bench-relabel --detections``
reads per sequence:

* a folder of per-frame files ``NNNNNN.txt`` (or ``N.txt``), 15 or 16 fields a line with the
  score last; a missing file means no detections in that frame, and a folder without any
  detection file is an error (a wrong folder, not a drive without cars);
* or one file in KITTI tracking layout (what trackers and the KITTI tracking labels use): a
  line per object, ``frame track_id`` and then the object's 15 or 16 fields. The track ids are
  the file's own; the map associates by itself. A file without any line is an error.

Either way every frame index must be one of the poses' lines.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from mapping.contracts.detections import Detection
from mapping.contracts.kitti import read_object_labels, read_tracking_labels

__all__ = ["detection_reader", "frame_files", "read_drive_detections"]


def frame_files(detections: Path, poses_path: Path, n_poses: int) -> dict[int, Path]:
    """Frame index → its detection file in folder ``detections`` (``NNNNNN.txt``; ``N.txt``
    without the zeros too).

    Raises:
        FileNotFoundError: no such folder.
        ValueError: a file names no frame of the poses, two files name the same frame, or the
            folder holds no detection file at all.
    """
    if not detections.is_dir():
        raise FileNotFoundError(f"{detections}: detections folder not found")
    files: dict[int, Path] = {}
    for path in sorted(detections.glob("*.txt")):
        if not path.stem.isdigit() or int(path.stem) >= n_poses:
            raise ValueError(f"{path}: no matching line in {poses_path} ({n_poses} poses)")
        k = int(path.stem)
        if k in files:
            raise ValueError(f"{path}: frame {k} also has {files[k].name}; keep one of them")
        files[k] = path
    if not files:
        others = sorted(p.name for p in detections.iterdir())[:3]
        found = (
            f" (it holds {', '.join(others)}{', …' if len(others) == 3 else ''})" if others else ""
        )
        raise ValueError(
            f"{detections}: no detection files NNNNNN.txt (KITTI, 16 fields, score last){found}"
        )
    return files


def _tracking_file(path: Path, poses_path: Path, n_poses: int) -> dict[int, list[Detection]]:
    """Frame index → its detections, from one KITTI tracking-layout file."""
    frames = read_tracking_labels(path)
    if not frames:
        raise ValueError(
            f"{path}: no detections (KITTI tracking layout: frame, track_id, 15 or 16 fields)"
        )
    if (last := max(frames)) >= n_poses:
        raise ValueError(f"{path}: frame {last} has no matching line in {poses_path} "
                         f"({n_poses} poses)")  # fmt: skip
    return frames


def detection_reader(
    detections: Path, poses_path: Path, n_poses: int
) -> Callable[[int], list[Detection]]:
    """Frame index → its detections, from a folder of per-frame files (each read when asked
    for) or from one tracking-layout file (read now). Its errors are found before any frame
    is read: a missing path, a frame that no pose has, no detections at all.

    Raises:
        KittiFormatError, FileNotFoundError, ValueError: messages name the file (and line).
    """
    if detections.is_file():
        frames = _tracking_file(detections, poses_path, n_poses)
        return lambda k: list(frames.get(k, []))
    if not detections.exists():
        raise FileNotFoundError(
            f"{detections}: not found (a folder of NNNNNN.txt, or one KITTI tracking file)"
        )
    files = frame_files(detections, poses_path, n_poses)
    return lambda k: read_object_labels(files[k]) if k in files else []


def read_drive_detections(
    detections: Path, poses_path: Path, n_poses: int
) -> list[list[Detection]]:
    """Every frame's detections (an empty list where a frame has none), as
    :func:`detection_reader` reads them."""
    read = detection_reader(detections, poses_path, n_poses)
    return [read(k) for k in range(n_poses)]
