"""Label sources of the self-training study, and their quality against ground truth.

A label source turns unlabeled posed sequences into a KITTI object-layout training set:

* ``naive``: the network's own single-frame detections above a high score threshold (what
  self-training without a map can do; bounded by the network itself);
* ``naive_no_heading``: the same detections with every heading unknown (a control: the
  map's labels leave most headings out too);
* ``proposed``: labels reprojected from the service's landmark map, score-weighted fusion;
* ``proposed_sigma``: the same map, fused with the network's predicted σ as weights;
* ``upper``: the sequences' ground truth (the upper bound).

Sequences are read in the KITTI odometry layout (``sequences/NN/image_2/``,
``sequences/NN/calib.txt``, ``poses/NN.txt``); ground truth, when present, in the synthetic
world's separate folder (``ground_truth/NN/label_02.txt`` with track ids, ``ground_truth/NN/tracks.json``), which
only the evaluation and the upper bound read.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping.contracts.detections import UNKNOWN_ALPHA, Detection, heading_known
from mapping.contracts.kitti import (
    read_poses,
    read_projection,
    read_times,
    read_tracking_labels,
    write_calib_file,
    write_object_labels,
)
from mapping.evaluation.metrics import MODERATE, Difficulty, Evaluation, evaluate
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import alpha_from_rotation_y
from service.client import Client, Frame

__all__ = [
    "LABEL_SOURCES",
    "PosedSequence",
    "label_quality",
    "load_sequences",
    "stream_sequence",
    "with_estimated_headings",
    "without_headings",
    "write_object_dataset",
]

LABEL_SOURCES = (
    "naive", "naive_no_heading", "proposed", "proposed_sigma", "reviewed", "upper"
)  # fmt: skip


@dataclass
class PosedSequence:
    """One drive on disk (KITTI odometry layout) and, if present, its ground truth.

    Attributes:
        name: sequence folder name ("00").
        images: image path per frame (index order).
        T_world_cam: (N, 4, 4) camera poses (reference camera = the labels' frame).
        camera: camera 2 (P2 of ``calib.txt``, the images' size).
        times: (N,) seconds.
        ground_truth: frame → labels, or None (real unlabeled logs).
        moving: ground-truth track id → True if that car moves.
    """

    name: str
    images: list[Path]
    T_world_cam: np.ndarray
    camera: Camera
    times: np.ndarray
    ground_truth: dict[int, list[Detection]] | None = None
    moving: dict[int, bool] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.images)


def _image_size(path: Path) -> tuple[int, int]:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: not a readable image")
    return image.shape[1], image.shape[0]


def load_sequences(root: str | os.PathLike) -> list[PosedSequence]:
    """Reads every sequence under ``root`` (KITTI odometry layout).

    Raises:
        ValueError: on a missing folder/file or a pose count that differs from the images.
    """
    root = Path(root)
    seq_root = root / "sequences"
    if not seq_root.is_dir():
        raise ValueError(f"{root}: no sequences/ folder (expected the KITTI odometry layout)")
    sequences = []
    for seq_dir in sorted(p for p in seq_root.iterdir() if p.is_dir()):
        name = seq_dir.name
        images = sorted((seq_dir / "image_2").glob("*.png")) + sorted(
            (seq_dir / "image_2").glob("*.jpg")
        )
        poses_path = root / "poses" / f"{name}.txt"
        if not images:
            raise ValueError(f"{seq_dir / 'image_2'}: no images")
        if not poses_path.is_file():
            raise ValueError(f"{poses_path}: missing (one pose per image)")
        T_world_cam = read_poses(poses_path)
        if len(T_world_cam) != len(images):
            raise ValueError(f"{poses_path}: {len(T_world_cam)} poses for {len(images)} images")
        width, height = _image_size(images[0])
        camera = Camera(read_projection(seq_dir / "calib.txt", "P2"), width, height)
        times_path = seq_dir / "times.txt"
        times = read_times(times_path) if times_path.is_file() else np.arange(len(images)) * 0.1
        gt_dir = root / "ground_truth" / name
        ground_truth, moving = None, {}
        if (gt_dir / "label_02.txt").is_file():
            by_frame = read_tracking_labels(gt_dir / "label_02.txt")
            ground_truth = {k: by_frame.get(k, []) for k in range(len(images))}
            if (gt_dir / "tracks.json").is_file():
                tracks = json.loads((gt_dir / "tracks.json").read_text())["tracks"]
                moving = {int(k): bool(v["moving"]) for k, v in tracks.items()}
        sequences.append(
            PosedSequence(name, images, T_world_cam, camera, times, ground_truth, moving)
        )
    if not sequences:
        raise ValueError(f"{seq_root}: no sequence folders")
    return sequences


def stream_sequence(
    client: Client,
    seq: PosedSequence,
    name: str,
    options: dict,
    detections: dict[int, list[Detection]] | None = None,
    on_frame: Callable[[int], None] | None = None,
    batch_size: int = 8,
) -> tuple[str, dict[int, list[Detection]]]:
    """Streams a sequence into a new service session over HTTP, in batches of frames (one
    request and one commit each; the map sees the frames in the same order).

    Args:
        client: service client.
        seq: the sequence.
        name: session name.
        options: session options (``score_threshold``, ``map`` fields, ...).
        detections: precomputed per-frame detections (fleet-side inference): sent with each
            image, so the service runs no model; None = the service's model detects.
        on_frame: called after each acknowledged frame.
        batch_size: frames per request.

    Returns:
        (session id, the detections the service recorded for each frame).
    """
    camera = {"P": seq.camera.P.ravel().tolist(), "width": seq.camera.width}
    camera["height"] = seq.camera.height
    session = client.create_session(camera=camera, name=name, options=options)
    recorded: dict[int, list[Detection]] = {}

    def frames():  # read as they are sent
        for k, path in enumerate(seq.images):
            dets = None
            if detections is not None:
                dets = [d.as_wire() for d in detections.get(k, [])]
            yield Frame(k, seq.T_world_cam[k], float(seq.times[k]), path.read_bytes(), dets)

    for reply in client.stream_frames(session["id"], frames(), batch_size):
        recorded[reply["index"]] = [Detection.from_wire(d) for d in reply["detections"]]
        if on_frame:
            on_frame(reply["index"])
    client.close_session(session["id"])
    return session["id"], recorded


def write_object_dataset(
    out_dir: str | os.PathLike,
    sequences: list[PosedSequence],
    labels: list[dict[int, list[Detection]]],
) -> Path:
    """Writes sequences' images with the given labels in the KITTI object layout.

    Frames are named ``<sequence index><frame index>`` (e.g. ``010042``) so several sequences
    share one folder. Images are hard-linked where possible (copied otherwise).
    """
    out = Path(out_dir)
    for sub in ("image_2", "label_2", "calib"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for s, (seq, seq_labels) in enumerate(zip(sequences, labels, strict=True)):
        calib = {"P2": seq.camera.P.ravel(), "R0_rect": np.eye(3).ravel()}
        for k, image in enumerate(seq.images):
            stem = f"{s:02d}{k:04d}"
            target = out / "image_2" / f"{stem}{image.suffix}"
            if not target.exists():
                try:
                    os.link(image, target)
                except OSError:
                    shutil.copyfile(image, target)
            write_object_labels(out / "label_2" / f"{stem}.txt", seq_labels.get(k, []))
            write_calib_file(out / "calib" / f"{stem}.txt", calib)
    return out


def without_headings(labels: dict[int, list[Detection]]) -> dict[int, list[Detection]]:
    """The same labels with every heading unknown (``alpha`` = UNKNOWN_ALPHA)."""
    return {k: [d.with_(alpha=UNKNOWN_ALPHA) for d in v] for k, v in labels.items()}


def with_estimated_headings(labels: dict[int, list[Detection]]) -> dict[int, list[Detection]]:
    """The same labels with every unknown ``alpha`` replaced by the one its ``rotation_y``
    implies: the heading estimate a label carries whether or not it vouches for it."""

    def estimated(d: Detection) -> Detection:
        if heading_known(d.alpha):
            return d
        x, _, z = d.location
        return d.with_(alpha=float(alpha_from_rotation_y(d.rotation_y, x, z)))

    return {k: [estimated(d) for d in v] for k, v in labels.items()}


def label_quality(
    sequences: list[PosedSequence],
    labels: list[dict[int, list[Detection]]],
    difficulty: Difficulty = MODERATE,
) -> Evaluation:
    """Labels of a source against the sequences' ground truth (static/moving recall groups).

    ``difficulty`` picks the ground truth that counts (default: moderate at KITTI's scale).

    Raises:
        ValueError: if a sequence has no ground truth.
    """
    frames = []
    groups: dict[int, str] = {}
    for seq, seq_labels in zip(sequences, labels, strict=True):
        if seq.ground_truth is None:
            raise ValueError(f"sequence {seq.name}: no ground truth to measure labels against")
        for k in range(len(seq)):
            gts = seq.ground_truth.get(k, [])
            for g in gts:
                groups[id(g)] = "moving" if seq.moving.get(g.track_id or -1, False) else "static"
            frames.append((seq_labels.get(k, []), gts))
    return evaluate(frames, difficulty=difficulty, group_of=lambda g: groups.get(id(g), "static"))
