"""Writing rendered data in the formats real data comes in.

* :func:`write_dataset` — the KITTI object layout: ``image_2/NNNNNN.png``, ``label_2/NNNNNN.txt``,
  ``calib/NNNNNN.txt`` (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo; P2 = the camera).
* :func:`write_sequences` — the KITTI odometry layout: ``sequences/NN/image_2/NNNNNN.png``,
  ``sequences/NN/calib.txt``, ``sequences/NN/times.txt``, ``poses/NN.txt`` (``T_world_cam``,
  world = the first camera of the sequence), and the ground truth in a separate folder that the
  pipeline never reads: ``ground_truth/NN/label_02.txt`` (KITTI tracking format, with track ids),
  ``ground_truth/NN/label_2/NNNNNN.txt`` (per-frame KITTI object labels) and
  ``ground_truth/NN/tracks.json`` (per track: moving or static, dims).

Both write ``manifest.json`` (generator version, seed, every parameter). Frame ``i`` is rendered
from entropy derived from (seed, i) only, so the output bytes do not depend on the number of
worker processes.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from mapping.contracts.kitti import (
    format_object_line,
    write_calib_file,
    write_object_labels,
    write_poses,
)
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import invert_transform
from trainer.synth.domains import DomainPreset, get_domain
from trainer.synth.labels import LabelConfig
from trainer.synth.render import Frame
from trainer.synth.scenes import (
    VIEW_SPACING_M,
    VIEWS_PER_STREET,
    frame_seed,
    kitti_camera,
    render_dataset_frame,
    render_drive_frame,
    simulate_drive,
)

__all__ = [
    "GENERATOR_VERSION",
    "kitti_calib",
    "manifest_matches",
    "write_dataset",
    "write_sequences",
]

GENERATOR_VERSION = "selfsup3d-synth 1.3"
# Fast lossless PNG: zlib level 1, Huffman-only, the "up" filter (≈13 ms at 1242×375, about
# the size of KITTI's own PNGs for these noisy images).
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]
PNG_PARAMS += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV ≥ 4.11
    PNG_PARAMS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]

# KITTI's LiDAR/IMU extrinsics (object benchmark, frame 000000), written for completeness.
TR_VELO_TO_CAM = np.array(
    [
        [7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
        [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
        [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01],
    ]
)
TR_IMU_TO_VELO = np.array(
    [
        [9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01],
        [-7.854027e-04, 9.998898e-01, -1.482298e-02, 3.195559e-01],
        [2.024406e-03, 1.482454e-02, 9.998881e-01, -7.997231e-01],
    ]
)
# Stereo baselines of KITTI's cameras relative to camera 0 (metres along x).
BASELINES = {"P0": 0.0, "P1": -0.537150, "P3": -0.470560}


def kitti_calib(camera: Camera) -> dict[str, np.ndarray]:
    """A KITTI object calib dict for ``camera`` (P2); P0, P1, P3 share its intrinsics."""
    K = camera.K
    calib: dict[str, np.ndarray] = {}
    for key in ("P0", "P1", "P2", "P3"):
        if key == "P2":
            calib[key] = camera.P
        else:
            calib[key] = K @ np.hstack([np.eye(3), np.array([[BASELINES[key]], [0.0], [0.0]])])
    calib["R0_rect"] = np.eye(3)  # the synthetic camera is already rectified
    calib["Tr_velo_to_cam"] = TR_VELO_TO_CAM
    calib["Tr_imu_to_velo"] = TR_IMU_TO_VELO
    return calib


def _manifest(kind: str, domain: DomainPreset, seed: int, camera: Camera, **params) -> dict:
    return {
        "generator": GENERATOR_VERSION,
        "kind": kind,
        "seed": int(seed),
        "domain": domain.as_dict(),
        "camera": camera.as_dict(),
        **params,
    }


def manifest_matches(
    folder: str | os.PathLike, kind: str, domain: DomainPreset, seed: int, camera: Camera, **params
) -> bool:
    """Whether ``folder`` holds data this generator version wrote with these settings: its
    ``manifest.json`` has every entry the manifest written now would have, equal as JSON."""
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        return False
    manifest = json.loads(path.read_text(encoding="utf-8"))
    want = json.loads(json.dumps(_manifest(kind, domain, seed, camera, **params)))
    return all(manifest.get(k) == v for k, v in want.items())


def _write_json(path: Path, data: dict) -> dict:
    """Writes ``data`` as JSON; returns it as read back (tuples become lists)."""
    text = json.dumps(data, indent=2, sort_keys=True)
    path.write_text(text + "\n", encoding="utf-8")
    return json.loads(text)


def _init_worker() -> None:
    """Worker processes: one OpenCV thread each (the pool already uses every core)."""
    cv2.setNumThreads(1)


def _run(fn, tasks: list, sizes: list[int], workers: int, progress: bool, desc: str) -> Iterable:
    """Maps fn over tasks in order, in ``workers`` processes, with a progress bar."""
    bar = tqdm(  # on a terminal only (disable=None): a log file gets no bar
        total=sum(sizes),
        desc=desc,
        unit="frame",
        disable=None if progress else True,
        dynamic_ncols=True,
    )
    try:
        if workers <= 1:
            for task, size in zip(tasks, sizes, strict=True):
                yield fn(task)
                bar.update(size)
        else:
            # "spawn": forking a parent whose OpenCV thread pool is running can deadlock.
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(workers, context, initializer=_init_worker) as pool:
                for result, size in zip(pool.map(fn, tasks, chunksize=1), sizes, strict=True):
                    yield result
                    bar.update(size)
    finally:
        bar.close()


# ---------------------------------------------------------------------------------------------
# Labeled datasets
# ---------------------------------------------------------------------------------------------


def _dataset_task(task: tuple) -> tuple[int, int, int]:
    out_dir, domain, seed, indices, camera_dict, label_cfg = task
    camera = Camera.from_dict(camera_dict)
    calib = kitti_calib(camera)
    n_cars = n_dontcare = 0
    for index in indices:
        frame = render_dataset_frame(domain, seed, index, camera, label_cfg)
        name = f"{index:06d}"
        cv2.imwrite(str(out_dir / "image_2" / f"{name}.png"), frame.image, PNG_PARAMS)
        write_object_labels(out_dir / "label_2" / f"{name}.txt", frame.labels, with_score=False)
        write_calib_file(out_dir / "calib" / f"{name}.txt", calib)
        n_cars += sum(d.type == "Car" for d in frame.labels)
        n_dontcare += sum(d.type == "DontCare" for d in frame.labels)
    return len(indices), n_cars, n_dontcare


def write_dataset(
    out_dir: str | os.PathLike,
    domain: DomainPreset | str,
    frames: int,
    seed: int = 0,
    camera: Camera | None = None,
    workers: int = 1,
    labels: LabelConfig | None = None,
    progress: bool = False,
) -> dict:
    """Renders ``frames`` labeled frames into a KITTI object layout directory.

    Args:
        out_dir: output directory (created; existing frame files are overwritten).
        domain: preset or its name.
        frames: number of frames (≥ 1).
        seed: dataset seed.
        camera: defaults to KITTI's camera 2 at 1242×375.
        workers: processes (the output does not depend on it).
        labels: label rules.
        progress: show a progress bar.

    Returns:
        The manifest (also written to ``out_dir/manifest.json``).
    """
    if frames < 1:
        raise ValueError(f"frames: expected ≥ 1, got {frames}")
    dom = get_domain(domain)
    camera = camera or kitti_camera()
    labels = labels or LabelConfig()
    out = Path(out_dir)
    for sub in ("image_2", "label_2", "calib"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    chunk = 2 * VIEWS_PER_STREET  # whole streets per task
    tasks = [
        (out, dom, seed, list(range(i, min(i + chunk, frames))), camera.as_dict(), labels)
        for i in range(0, frames, chunk)
    ]
    totals = np.zeros(3, dtype=int)
    sizes = [len(task[3]) for task in tasks]
    for result in _run(_dataset_task, tasks, sizes, workers, progress, f"synth {dom.name}"):
        totals += result
    manifest = _manifest(
        "dataset",
        dom,
        seed,
        camera,
        frames=frames,
        views_per_street=VIEWS_PER_STREET,
        view_spacing_m=VIEW_SPACING_M,
        labels=asdict(labels),
        layout="kitti_object",
        counts={"frames": int(totals[0]), "cars": int(totals[1]), "dontcare": int(totals[2])},
    )
    return _write_json(out / "manifest.json", manifest)


# ---------------------------------------------------------------------------------------------
# Sequences
# ---------------------------------------------------------------------------------------------

_DRIVE_CACHE: dict[tuple, object] = {}


def _drive(domain: DomainPreset, seed: int, sequence: int, frames: int, fps: float):
    key = (domain.name, seed, sequence, frames, fps)
    if key not in _DRIVE_CACHE:
        _DRIVE_CACHE.clear()
        _DRIVE_CACHE[key] = simulate_drive(domain, frame_seed(seed, sequence, 1), frames, fps)
    return _DRIVE_CACHE[key]


def _tracking_lines(index: int, frame: Frame) -> list[str]:
    return [
        f"{index} {-1 if d.track_id is None else d.track_id} {format_object_line(d, False)}"
        for d in frame.labels
    ]


def _sequence_task(task: tuple) -> tuple[int, list[int], list[list[str]]]:
    out_dir, domain, seed, sequence, frames, fps, indices, camera_dict, label_cfg = task
    camera = Camera.from_dict(camera_dict)
    drive = _drive(domain, seed, sequence, frames, fps)
    seq_dir = out_dir / "sequences" / f"{sequence:02d}"
    gt_dir = out_dir / "ground_truth" / f"{sequence:02d}"
    lines = []
    for index in indices:
        frame = render_drive_frame(drive, index, camera, label_cfg)
        name = f"{index:06d}"
        cv2.imwrite(str(seq_dir / "image_2" / f"{name}.png"), frame.image, PNG_PARAMS)
        write_object_labels(gt_dir / "label_2" / f"{name}.txt", frame.labels, with_score=False)
        lines.append(_tracking_lines(index, frame))
    return sequence, indices, lines


def write_sequences(
    out_dir: str | os.PathLike,
    domain: DomainPreset | str,
    count: int,
    frames: int,
    seed: int = 0,
    camera: Camera | None = None,
    workers: int = 1,
    fps: float = 10.0,
    labels: LabelConfig | None = None,
    progress: bool = False,
) -> dict:
    """Renders ``count`` drives of ``frames`` frames in the KITTI odometry layout.

    Args:
        out_dir: output directory.
        domain: preset or its name.
        count: number of sequences (≥ 1).
        frames: frames per sequence (≥ 1).
        seed: seed.
        camera: defaults to KITTI's camera 2 at 1242×375.
        workers: processes (the output does not depend on it).
        fps: frame rate (``times.txt``).
        labels: label rules of the ground truth.
        progress: show a progress bar.

    Returns:
        The manifest (also written to ``out_dir/manifest.json``).
    """
    if count < 1 or frames < 1:
        raise ValueError(f"count and frames: expected ≥ 1, got {count}, {frames}")
    dom = get_domain(domain)
    camera = camera or kitti_camera()
    labels = labels or LabelConfig()
    out = Path(out_dir)
    calib = kitti_calib(camera)
    odometry_calib = {k: calib[k] for k in ("P0", "P1", "P2", "P3")}
    odometry_calib["Tr"] = TR_VELO_TO_CAM
    sequences_info = [
        _write_sequence_files(out, dom, seed, seq, frames, fps, odometry_calib)
        for seq in range(count)
    ]
    chunk = 10
    tasks = [
        (
            out,
            dom,
            seed,
            seq,
            frames,
            fps,
            list(range(i, min(i + chunk, frames))),
            camera.as_dict(),
            labels,
        )
        for seq in range(count)
        for i in range(0, frames, chunk)
    ]
    lines: dict[int, dict[int, list[str]]] = {seq: {} for seq in range(count)}
    sizes = [len(task[6]) for task in tasks]
    desc = f"synth {dom.name} sequences"
    for seq, indices, chunk_lines in _run(_sequence_task, tasks, sizes, workers, progress, desc):
        lines[seq].update(zip(indices, chunk_lines, strict=True))
    n_labels = sum(_write_tracking_labels(out, seq, lines[seq]) for seq in range(count))
    manifest = _manifest(
        "sequences",
        dom,
        seed,
        camera,
        count=count,
        frames=frames,
        fps=fps,
        labels=asdict(labels),
        layout="kitti_odometry",
        ground_truth="ground_truth/NN/label_02.txt (KITTI tracking), label_2/, tracks.json",
        sequences=sequences_info,
        counts={"labels": n_labels},
    )
    return _write_json(out / "manifest.json", manifest)


def _write_sequence_files(out: Path, dom, seed: int, seq: int, frames: int, fps: float,
                          odometry_calib: dict) -> dict:  # fmt: skip
    """A sequence's folders, poses (relative to its first frame), times, calibration and
    tracks; returns its manifest entry."""
    seq_dir, gt_dir = out / "sequences" / f"{seq:02d}", out / "ground_truth" / f"{seq:02d}"
    (seq_dir / "image_2").mkdir(parents=True, exist_ok=True)
    (gt_dir / "label_2").mkdir(parents=True, exist_ok=True)
    (out / "poses").mkdir(parents=True, exist_ok=True)
    drive = _drive(dom, seed, seq, frames, fps)
    T0_inv = invert_transform(drive.T_world_cam[0])
    T_first_cam = T0_inv @ drive.T_world_cam
    T_first_cam[0] = np.eye(4)
    write_poses(out / "poses" / f"{seq:02d}.txt", T_first_cam)
    (seq_dir / "times.txt").write_text("".join(f"{t:.6e}\n" for t in drive.times), encoding="utf-8")
    write_calib_file(seq_dir / "calib.txt", odometry_calib)
    tracks = {
        str(c.track_id): {"moving": c.motion is not None, "dims": list(c.shape.dims)}
        for c in drive.world.cars
    }
    _write_json(gt_dir / "tracks.json", {"tracks": tracks})
    return {"sequence": f"{seq:02d}", "frames": frames, "distance_m": _path_length(drive)}


def _write_tracking_labels(out: Path, seq: int, lines: dict[int, list[str]]) -> int:
    """A sequence's KITTI tracking ground truth (frame by frame); returns its label count."""
    all_lines = [line for k in sorted(lines) for line in lines[k]]
    (out / "ground_truth" / f"{seq:02d}" / "label_02.txt").write_text(
        "".join(line + "\n" for line in all_lines), encoding="utf-8"
    )
    return len(all_lines)


def _path_length(drive) -> float:
    t = drive.T_world_cam[:, :3, 3]
    return float(np.sum(np.linalg.norm(np.diff(t, axis=0), axis=1))) if len(t) > 1 else 0.0
