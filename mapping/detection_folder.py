"""A drive's per-frame detections as files: one KITTI object file per frame, score last.

The layout ``selfsup3d relabel --detections`` reads and ``selfsup3d bench-relabel
--detections`` reads per sequence: ``NNNNNN.txt`` (or ``N.txt``) in one folder, 16 fields a
line with the score last. A missing file means no detections in that frame; a folder without
any detection file is an error (a wrong folder, not a drive without cars).
"""

from __future__ import annotations

from pathlib import Path

from mapping.detections import Detection
from mapping.kitti import read_object_labels

__all__ = ["detection_files", "read_detection_folder"]


def detection_files(detections: Path, poses_path: Path, n_poses: int) -> dict[int, Path]:
    """Frame index → its detection file (``NNNNNN.txt``; ``N.txt`` without the zeros too).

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


def read_detection_folder(
    detections: Path, poses_path: Path, n_poses: int
) -> list[list[Detection]]:
    """Every frame's detections (an empty list where a frame has no file).

    Raises:
        KittiFormatError, FileNotFoundError, ValueError: as :func:`detection_files` and
            :func:`mapping.kitti.read_object_labels` (messages name the file and line).
    """
    files = detection_files(detections, poses_path, n_poses)
    return [read_object_labels(files[k]) if k in files else [] for k in range(n_poses)]
