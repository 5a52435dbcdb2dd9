"""``selfsup3d relabel``: fuse per-frame detections into landmarks and write consistent labels.

Inputs: a calib file with ``P2`` (object or odometry style), a KITTI ``poses.txt`` (one
``T_world_cam`` line per frame), and the detections: a folder of per-frame KITTI detection
files (``NNNNNN.txt`` or ``N.txt``, 16 fields with the score last; a missing file means no
detections, a folder without any is an error) or one file in KITTI tracking layout (``frame
track_id`` before each object's fields; :mod:`mapping.contracts.detection_files`).
Optionally ``--images`` (``NNNNNN.png`` / ``.jpg`` of camera 2, used for ORB descriptors).

Image size: ``--image-size W H`` if given; else read from the first image when ``--images``
is given; else KITTI's 1242×375.

Outputs in ``--out``: one KITTI label file (with score) per pose line, ``NNNNNN.txt`` (empty
when there is nothing), and ``landmarks.json`` (the map's landmarks plus the config used).
Frames are processed in order; all labels are written after the last frame, so every frame
benefits from every observation. Bad input exits 2 with one line naming the file and line.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mapping.contracts.detection_files import detection_reader
from mapping.contracts.kitti import read_poses, read_projection, write_object_labels
from mapping.geometry.camera import Camera
from mapping.labels.difficulty import DIFFICULTIES, select
from mapping.labels.score_scale import thresholds
from mapping.landmark_map import LandmarkMap, intake_refusal
from mapping.map.config import MapConfig
from selfsup3d.command import ArgumentParser, command

__all__ = ["main", "relabel"]

KITTI_SIZE = (1242, 375)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _image_path(folder: Path, index: int) -> Path | None:
    for suffix in IMAGE_SUFFIXES:
        path = folder / f"{index:06d}{suffix}"
        if path.exists():
            return path
    return None


def _read_image(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{path}: not a readable image")
    return image


def _image_size(args: argparse.Namespace) -> tuple[int, int]:
    if args.image_size:
        return tuple(args.image_size)
    if args.images:
        first = sorted(p for p in args.images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not first:
            raise ValueError(f"{args.images}: no images (*.png, *.jpg)")
        h, w = _read_image(first[0]).shape[:2]
        return w, h
    return KITTI_SIZE


def relabel(
    calib: Path,
    poses_path: Path,
    detections: Path,
    out: Path,
    images: Path | None = None,
    image_size: tuple[int, int] = KITTI_SIZE,
    config: MapConfig | None = None,
    progress: bool = True,
    ignored: Counter[str] | None = None,
    difficulty: str = "all",
) -> LandmarkMap:
    """Runs the relabel pipeline (see the module docstring) and returns the map; ``ignored``,
    when given, counts the detections the map did not take in, by why
    (:func:`~mapping.landmark_map.intake_refusal`); the label files hold the labels within
    ``difficulty`` (:mod:`mapping.labels.difficulty`).

    Raises:
        KittiFormatError, FileNotFoundError, ValueError: on bad input (messages name the file).
    """
    camera = Camera.from_P(read_projection(calib), *image_size)
    T_world_cam = read_poses(poses_path)  # (N, 4, 4)
    if len(T_world_cam) == 0:
        raise ValueError(f"{poses_path}: no poses")
    read = detection_reader(detections, poses_path, len(T_world_cam))
    m = LandmarkMap(camera, config or MapConfig())
    frames = range(len(T_world_cam))
    # A bar on a terminal only (disable=None); a log gets the summary line.
    for k in tqdm(frames, desc="relabel", unit="frame", disable=None if progress else True):
        dets = read(k)
        image = None
        if images is not None:
            image_path = _image_path(images, k)
            image = _read_image(image_path) if image_path else None
        try:
            update = m.add_frame(k, T_world_cam[k], dets, image)
        except ValueError as exc:
            raise ValueError(f"{poses_path}:{k + 1}: {exc}") from None
        if ignored is not None and update.rejected:  # why, for the ones the map left out
            ignored.update(
                why  # a detection without a landmark is one the map refused
                for d, lid in zip(dets, update.landmark_ids, strict=True)
                if lid is None and (why := intake_refusal(d, m.config)) is not None
            )
    out.mkdir(parents=True, exist_ok=True)
    for k in range(len(T_world_cam)):
        labels = select(m.labels_for_frame(k), difficulty)
        write_object_labels(out / f"{k:06d}.txt", labels, with_score=True)
    payload = {
        "revision": m.revision,
        "config": m.config.as_dict(),
        "landmarks": m.landmarks_json(),
    }
    (out / "landmarks.json").write_text(json.dumps(payload, indent=1), encoding="utf-8")
    return m


@command("selfsup3d relabel")
def main(argv: list[str]) -> int:
    parser = ArgumentParser(
        prog="selfsup3d relabel",
        description="Fuse per-frame KITTI detections into landmarks; write one label file per frame.",
    )
    parser.add_argument("--calib", type=Path, required=True, help="calib file with P2")
    parser.add_argument(
        "--poses", type=Path, required=True, help="poses.txt (T_world_cam per line)"
    )
    parser.add_argument(
        "--detections",
        type=Path,
        required=True,
        help="folder of NNNNNN.txt (KITTI object lines, score last), or one file in KITTI "
        "tracking layout (frame, track_id, then the object's fields)",
    )
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--images", type=Path, help="folder of camera-2 images NNNNNN.png/.jpg")
    parser.add_argument(
        "--image-size",
        type=int,
        nargs=2,
        metavar=("W", "H"),
        help="default: first image, else 1242 375",
    )
    parser.add_argument("--config", type=Path, help="MapConfig as JSON (unknown keys are an error)")
    parser.add_argument(
        "--difficulty",
        choices=list(DIFFICULTIES),
        default="all",
        help="write the labels of this KITTI difficulty (every label carries its truncated and "
        "occluded fields; default: all)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    config = None
    if args.config:
        try:
            config = MapConfig.from_dict(json.loads(args.config.read_text(encoding="utf-8")))
        except (json.JSONDecodeError, TypeError) as exc:
            raise ValueError(f"{args.config}: {exc}") from None
    if args.images and not args.images.is_dir():
        raise FileNotFoundError(f"{args.images}: images folder not found")
    size = _image_size(args)
    if min(size) <= 0:
        raise ValueError(f"--image-size: expected positive W H, got {size[0]} {size[1]}")
    ignored: Counter[str] = Counter()
    m = relabel(
        args.calib,
        args.poses,
        args.detections,
        args.out,
        args.images,
        size,
        config,
        not args.quiet,
        ignored,
        args.difficulty,
    )
    print(
        f"wrote {len(m.frame_indices())} label files and landmarks.json ({len(m)} landmarks) to {args.out}",
        file=sys.stderr,
    )
    print(_intake(m, ignored), file=sys.stderr)
    if (scale := m.score_scale()) < 1.0:
        print(_scaled(m.config, scale), file=sys.stderr)
    return 0


def _scaled(config: MapConfig, scale: float) -> str:
    """One line: the label thresholds as the drive's score scale applied them."""
    c, t = config.labels, thresholds(config.labels, scale)
    applied = [f"confirm_score {c.confirm_score:g} as {t.confirm:.2f}"]
    if t.passthrough <= 1.0:  # in effect (above 1: off)
        applied.append(f"passthrough_score {c.passthrough_score:g} as {t.passthrough:.2f}")
    return (
        f"this drive's detections score lower than the label thresholds assume ({scale:.2f}x): "
        f"{', '.join(applied)} (calibration.score_scale_landmarks 0 turns this off)"
    )


def _intake(m: LandmarkMap, ignored: Counter[str]) -> str:
    """One line: how many of the detections read the map took in, and why it ignored the
    others (how many by each rule, most first)."""
    ids = [lid for k in m.frame_indices() for lid in m.assignments(k)]
    taken = sum(lid is not None for lid in ids)
    line = f"the map took in {taken} of {len(ids)} detections"
    if ignored:
        reasons = ", ".join(f"{n} {why}" for why, n in ignored.most_common())
        line += f"; it ignored {reasons}"
    return line
