"""Drive-log archives (KITTI odometry layout): safe extraction and reading.

A drive log is a tar (optionally gzip/bz2/xz compressed) or zip archive holding ``calib.txt``
(with ``P2``), ``poses.txt`` (``T_world_cam`` per frame), ``times.txt`` and ``image_2/NNNNNN.png``
(or ``.jpg``), one image per pose line, either at the top level or inside one folder.

Extraction refuses absolute paths, ``..`` components, links and special files, and stops at a
configured total size, so an archive can never write outside its folder or fill the disk.
"""

from __future__ import annotations

import mmap
import os
import shutil
import tarfile
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO

import numpy as np

from mapping.contracts.kitti import KittiFormatError, read_poses, read_projection, read_times
from mapping.geometry.camera import Camera
from service.cameras import CameraInvalid, checked_camera
from service.errors import InvalidInput, TooLarge
from service.image_guard import check_decode_cost
from service.images import MAX_IMAGE_SIDE, image_size

__all__ = ["DriveLog", "extract_archive", "find_image", "read_drive_log"]

REQUIRED_FILES = ("calib.txt", "poses.txt", "times.txt")
_COPY_CHUNK = 1 << 20


def _safe_name(name: str) -> PurePosixPath:
    path = PurePosixPath(name.replace("\\", "/"))
    if path.is_absolute() or name.startswith(("/", "\\")) or (path.parts and ":" in path.parts[0]):
        raise InvalidInput(f"member {name!r} has an absolute path", "archive")
    if any(part == ".." for part in path.parts):
        raise InvalidInput(f"member {name!r} escapes the archive folder ('..')", "archive")
    return path


def _copy_limited(src: IO[bytes], dst_path: Path, budget: list[int], name: str) -> None:
    dst_path.parent.mkdir(parents=True, exist_ok=True)
    with open(dst_path, "wb") as dst:
        while chunk := src.read(_COPY_CHUNK):
            budget[0] -= len(chunk)
            if budget[0] < 0:
                raise TooLarge(f"extracted contents exceed the limit (at {name!r})", "archive")
            dst.write(chunk)


def extract_archive(archive: Path, dest: Path, max_bytes: int) -> Path:
    """Extracts a tar or zip archive safely into ``dest``; returns the log's root folder.

    Raises:
        InvalidInput: field ``archive``: not an archive, unsafe member, or no ``calib.txt``.
        TooLarge: the extracted size would exceed ``max_bytes``.
    """
    dest.mkdir(parents=True, exist_ok=True)
    budget = [max_bytes]
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as zf:
                for info in zf.infolist():
                    path = _safe_name(info.filename)
                    mode = (info.external_attr >> 16) & 0o170000
                    if mode == 0o120000:
                        raise InvalidInput(f"member {info.filename!r} is a symlink", "archive")
                    if info.is_dir():
                        continue
                    with zf.open(info) as src:
                        _copy_limited(src, dest / path, budget, info.filename)
        elif tarfile.is_tarfile(archive):
            with tarfile.open(archive, mode="r:*") as tf:
                for member in tf:
                    path = _safe_name(member.name)
                    if member.issym() or member.islnk():
                        raise InvalidInput(f"member {member.name!r} is a link", "archive")
                    if member.isdir():
                        continue
                    if not member.isfile():
                        raise InvalidInput(f"member {member.name!r} is not a file", "archive")
                    extracted = tf.extractfile(member)
                    assert extracted is not None
                    _copy_limited(extracted, dest / path, budget, member.name)
        else:
            raise InvalidInput("not a tar or zip archive", "archive")
    except (tarfile.TarError, zipfile.BadZipFile, EOFError, OSError) as exc:
        shutil.rmtree(dest, ignore_errors=True)
        raise InvalidInput(f"corrupt archive: {exc}", "archive") from None
    except (InvalidInput, TooLarge):
        shutil.rmtree(dest, ignore_errors=True)
        raise
    roots = sorted(p.parent for p in dest.rglob("calib.txt"))
    if not roots:
        shutil.rmtree(dest, ignore_errors=True)
        raise InvalidInput("missing calib.txt (KITTI odometry layout expected)", "archive")
    return roots[0]


@dataclass(frozen=True)
class DriveLog:
    """A validated drive log on disk.

    Attributes:
        root: its folder.
        camera: camera 2 (``P2`` of calib.txt, the image size all headers declare).
        T_world_cam: (N, 4, 4) poses.
        times: (N,) seconds.
    """

    root: Path
    camera: Camera
    T_world_cam: np.ndarray
    times: np.ndarray

    def __len__(self) -> int:
        return len(self.T_world_cam)


def find_image(root: Path, index: int) -> Path | None:
    for ext in ("png", "jpg", "jpeg"):
        path = root / "image_2" / f"{index:06d}.{ext}"
        if path.is_file():
            return path
    return None


def read_drive_log(root: Path) -> DriveLog:
    """Reads and checks a drive log folder (every file present and well-formed).

    Images are checked from their headers alone (one size for all, at most MAX_IMAGE_SIDE a
    side); they are decoded later, once each, by the job.

    Raises:
        InvalidInput: naming the file (``calib.txt``, ``poses.txt``, ``times.txt``,
            ``image_2/NNNNNN.png``) and what is wrong with it.
    """
    for name in REQUIRED_FILES:
        if not (root / name).is_file():
            raise InvalidInput("missing from the archive", name)
    try:
        P = read_projection(root / "calib.txt", "P2")
        T_world_cam = read_poses(root / "poses.txt")
        times = read_times(root / "times.txt")
    except KittiFormatError as exc:
        name = Path(exc.path).name if exc.path else "archive"
        raise InvalidInput(str(exc).replace(str(root) + "/", ""), name) from None
    except UnicodeDecodeError:
        raise InvalidInput("not a text file", "archive") from None
    if len(T_world_cam) == 0:
        raise InvalidInput("no poses", "poses.txt")
    if len(times) != len(T_world_cam):
        # The file that disagrees with the images is the one at fault (a truncated poses.txt
        # beside complete images and times is poses.txt's error, not times.txt's).
        images = sum(
            find_image(root, i) is not None for i in range(max(len(times), len(T_world_cam)))
        )
        odd = "poses.txt" if images == len(times) else "times.txt"
        raise InvalidInput(
            f"{len(T_world_cam)} poses and {len(times)} timestamps (image_2 holds {images} "
            "of those frames)",
            odd,
        )
    missing = [i for i in range(len(T_world_cam)) if find_image(root, i) is None]
    if missing:
        raise InvalidInput(
            f"missing {len(missing)} image(s), first image_2/{missing[0]:06d}.png", "image_2"
        )
    beyond = find_image(root, len(T_world_cam))
    if beyond is not None:  # the frames after the last pose would be dropped without a word
        raise InvalidInput(
            f"{len(T_world_cam)} poses, but image_2 also holds {beyond.relative_to(root)} "
            "(one pose per image)",
            "poses.txt",
        )
    width, height = _image_sizes(root, len(T_world_cam))
    try:
        camera = checked_camera(width, height, P=P)
    except CameraInvalid as exc:  # the request's camera.P, named as the file names it
        raise InvalidInput(f"calib.txt: field 'P2': {exc.message}", "calib.txt") from None
    return DriveLog(root, camera, T_world_cam, times)


def _header_size(path: Path, field: str) -> tuple[int, int]:
    """(width, height) from an image file's header, once its structure is checked for what
    no camera writes (:func:`service.image_guard.check_decode_cost`: a JPEG's markers are
    walked, its scans' data skipped by a search; a PNG's IHDR alone)."""
    with open(path, "rb") as f:
        if os.fstat(f.fileno()).st_size == 0:
            raise InvalidInput("empty image", field)
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            ext, width, height = image_size(data, field)
            check_decode_cost(data, ext, width, height, field)
    return width, height


def _image_sizes(root: Path, n: int) -> tuple[int, int]:
    """The log's image size: every image's header must declare the first one's, ≤ MAX_IMAGE_SIDE.

    Headers and markers only (PNG IHDR / JPEG SOF, its scans counted): no image is decoded
    here, so a pixel bomb or a scan bomb in a log is refused at upload, before a session
    exists.

    Raises:
        InvalidInput: naming the image (``image_2/NNNNNN.png``).
    """
    size = None
    for i in range(n):
        path = find_image(root, i)
        assert path is not None  # the caller checked every image exists
        field = f"image_2/{path.name}"
        width, height = _header_size(path, field)
        if size is None:
            if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE:
                raise InvalidInput(
                    f"{width}×{height} image: at most {MAX_IMAGE_SIDE} pixels a side", field
                )
            size = (width, height)
        elif (width, height) != size:
            raise InvalidInput(
                f"expected {size[0]}×{size[1]} (the log's first image), got {width}×{height}",
                field,
            )
    assert size is not None  # the caller checked there is at least one pose
    return size
