"""Runs AB3DMOT (``pure-ab-3d-mot``, unedited) on detections written by ``bench/ab3dmot_peer.py``.

    .venv-ab3dmot/bin/python bench/peers/ab3dmot_runner.py IN_DIR OUT_DIR [REPEAT]

Imports only numpy and the tracker, so that it runs in the peer's own environment
(``make ab3dmot-venv``), whose numpy pin the project's does not meet. ``IN_DIR`` holds
``settings.json`` (a list of settings: :data:`SETTING_KEYS`) and one ``NNNN.npz`` per sequence:

* ``T_world_cam``: (N, 4, 4) camera poses, one per frame.
* ``detections``: (M, 9) rows ``frame, h, w, l, x, y, z, rotation_y, score``: KITTI boxes in
  the camera frame (bottom centre, metres, radians).

For each setting and sequence the runner turns each frame's detections into the world frame
through its pose (:func:`boxes_to_world`; the tracker's heading is the yaw about the world y
axis), calls ``Ab3DMot.track`` once per frame, and writes ``OUT_DIR/<setting>/NNNN.npz``:

* ``tracks``: (K, 11) rows ``frame, track_id, h, w, l, x, y, z, yaw, score, observed``: what the
  tracker outputs in each frame (confirmed tracks, and tracks coasting on their prediction
  for fewer than ``max_age`` frames), world frame; ``score`` and ``observed`` are those of the
  track's last detection (``observed`` < ``frame``: the box is a coasting prediction).
* ``cpu_seconds``: :func:`time.process_time` over the frame loop (the world transform, the
  tracker and the output rows), the least of ``REPEAT`` (1) passes; not the library's import,
  nor file input or output.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

# A setting: a name, the tracker's own attributes (its defaults are the original AB3DMOT's
# KITTI Car configuration: Hungarian matching on 3D GIoU ≥ -0.2, min_hits 3, max_age 2; the
# Kalman filter's standard deviations) and the score a detection needs to be given to it
# (min_score; none by default). A distance metric's threshold is a negative affinity.
NUMBERS = (
    "threshold", "min_hits", "max_age", "measurement_std_dev", "proc_std_dev", "proc_vel_std_dev"
)  # fmt: skip
SETTING_KEYS = ("name", "algorithm", "metric", *NUMBERS, "min_score")


def boxes_to_world(T_world_cam: np.ndarray, boxes_cam: np.ndarray) -> np.ndarray:
    """KITTI boxes from the camera frame to the world frame.

    Args:
        T_world_cam: (4, 4) pose of the camera.
        boxes_cam: (N, 7) rows ``h, w, l, x, y, z, rotation_y`` (camera frame).

    Returns:
        (N, 7) rows ``h, w, l, x, y, z, yaw`` with the bottom centre in the world frame and
        ``yaw`` the heading of the box's length axis about the world y axis, in [-π, π).
    """
    boxes_cam = np.asarray(boxes_cam, dtype=np.float64).reshape(-1, 7)
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    out = boxes_cam.copy()
    out[:, 3:6] = boxes_cam[:, 3:6] @ R.T + t
    ry = boxes_cam[:, 6]
    axis_cam = np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], axis=1)  # rot_y(ry) x̂
    axis_world = axis_cam @ R.T
    yaw = np.arctan2(-axis_world[:, 2], axis_world[:, 0])
    out[:, 6] = (yaw + np.pi) % (2 * np.pi) - np.pi
    return out


def make_tracker(setting: dict):
    """An ``Ab3DMot`` with ``setting``'s attributes over its defaults."""
    from pure_ab_3d_mot.dist_metrics import MetricKind
    from pure_ab_3d_mot.matching import MatchingAlgorithm
    from pure_ab_3d_mot.tracker import Ab3DMot

    unknown = set(setting) - set(SETTING_KEYS)
    if unknown:
        raise ValueError(f"setting {setting.get('name')!r}: unknown keys {sorted(unknown)}")
    tracker = Ab3DMot()
    if "algorithm" in setting:
        tracker.algorithm = MatchingAlgorithm(setting["algorithm"])
    if "metric" in setting:
        tracker.metric = MetricKind(setting["metric"])
    for key in NUMBERS:
        if key in setting:
            setattr(tracker, key, type(getattr(tracker, key))(setting[key]))
    return tracker


def track_sequence(
    setting: dict, T_world_cam: np.ndarray, detections: np.ndarray
) -> tuple[np.ndarray, float]:
    """(tracks (K, 11), CPU seconds) of one sequence (see the module docstring)."""
    min_score = float(setting.get("min_score", -np.inf))
    detections = detections[detections[:, 8] >= min_score]
    detections = detections[np.argsort(detections[:, 0], kind="stable")]
    n_frames = len(T_world_cam)
    bounds = np.searchsorted(detections[:, 0], np.arange(n_frames + 1) - 0.5)
    rows = []
    tracker = make_tracker(setting)  # (the first call imports the library: not timed)
    start = time.process_time()
    for k in range(n_frames):
        dets = detections[bounds[k] : bounds[k + 1]]
        world = boxes_to_world(T_world_cam[k], dets[:, 1:8])
        info = np.stack([dets[:, 8], dets[:, 0]], axis=1)  # score, observed frame
        out = tracker.track({"dets": world, "info": info})[0]
        if len(out):  # h, w, l, x, y, z, yaw, id, score, observed → frame, id, h, …, observed
            frame = np.full((len(out), 1), k)
            rows.append(np.concatenate([frame, out[:, 7:8], out[:, :7], out[:, 8:10]], axis=1))
    cpu = time.process_time() - start
    return (np.concatenate(rows) if rows else np.zeros((0, 11))), cpu


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) not in (2, 3):
        print("usage: ab3dmot_runner.py IN_DIR OUT_DIR [REPEAT]", file=sys.stderr)
        return 2
    in_dir, out_dir = Path(args[0]), Path(args[1])
    repeat = int(args[2]) if len(args) == 3 else 1
    settings = json.loads((in_dir / "settings.json").read_text(encoding="utf-8"))
    sequences = sorted(in_dir.glob("*.npz"))
    for i, setting in enumerate(settings):
        folder = out_dir / str(i)
        folder.mkdir(parents=True, exist_ok=True)
        total = 0.0
        for path in sequences:
            with np.load(path) as data:
                T, dets = data["T_world_cam"], data["detections"]
            tracks, cpu = track_sequence(setting, T, dets)
            for _ in range(repeat - 1):  # the same tracks again (the tracker is deterministic)
                cpu = min(cpu, track_sequence(setting, T, dets)[1])
            total += cpu
            np.savez(folder / path.name, tracks=tracks, cpu_seconds=cpu)
        print(f"AB3DMOT {setting.get('name', i)}: {total:.2f} CPU s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
