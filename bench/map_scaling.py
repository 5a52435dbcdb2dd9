"""Landmark-map speed: ms/frame with 100 vs 10,000 landmarks, and a 1000-frame sequence.

    python bench/map_scaling.py [--frames 1000]

1. Scaling: a map is pre-filled with N parked cars spread along a long road (only a few
   dozen near any camera position), then a drive past 10 cars is timed frame by frame
   (``add_frame`` + ``labels_for_frame``). Per-frame cost should not depend on N.
2. A 1000-frame drive (no images) past a parked car every 8 m on both sides, with the
   simulated detector of :mod:`mapping.benchmark.simulate`: total add_frame + labels time on one core.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from mapping.benchmark.simulate import SimulatedDetector
from mapping.contracts.detections import Detection
from mapping.geometry.boxes import box_corners, box_from_world, project_boxes
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import alpha_from_rotation_y, make_transform, rot_y
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig

CAMERA = Camera.from_P(np.array([721.5, 0, 609.6, 0, 0, 721.5, 172.9, 0, 0, 0, 1, 0]), 1242, 375)
DIMS = np.array([1.5, 1.6, 3.9])


def pose(k: int) -> np.ndarray:
    return make_transform(np.eye(3), np.array([0.0, 0.0, 1.0 * k]))


def ground_truth(T: np.ndarray, cars: np.ndarray) -> list[Detection]:
    """Ground-truth detections of the cars (N, 4: x, y, z, yaw in the world) near the camera."""
    near = cars[np.abs(cars[:, 2] - T[2, 3]) < 80.0]
    out = []
    if len(near) == 0:
        return out
    loc, ry = box_from_world(T, near[:, :3], rot_y(near[:, 3]))
    for i in np.flatnonzero(loc[:, 2] > 3.0):
        box, valid = project_boxes(CAMERA, box_corners(DIMS, loc[i], ry[i])[None])
        if valid[0]:
            out.append(Detection(alpha=float(alpha_from_rotation_y(ry[i], loc[i, 0], loc[i, 2])), bbox=tuple(box[0]),
                                 dims=tuple(DIMS), location=tuple(loc[i]), rotation_y=float(ry[i]), track_id=i))  # fmt: skip
    return out


def parked_cars(n: int, spacing: float, start: float = 0.0) -> np.ndarray:
    side = np.where(np.arange(n) % 2 == 0, -4.0, 4.0)
    z = start + spacing * (np.arange(n) // 2)
    return np.stack([side, np.full(n, 1.6), z, np.full(n, 0.2)], axis=1)


def scaling(n_landmarks: int, frames: int = 60) -> float:
    """ms/frame of a 60-frame drive in a map pre-filled with n_landmarks (elsewhere)."""
    m = LandmarkMap(CAMERA, MapConfig())
    far = parked_cars(n_landmarks, 8.0, start=-8.0 * n_landmarks / 2 - 200.0)
    # Pre-fill: every far car seen 3 times from cameras beside it.
    for k in range(0, len(far), 10):
        block = far[k : k + 10]
        zc = block[:, 2].min() - 15.0
        for j in range(3):
            T = make_transform(np.eye(3), np.array([0.0, 0.0, zc + j]))
            m.add_frame(100000 + 3 * k + j, T, ground_truth(T, block))
    assert len(m) >= n_landmarks * 0.9, len(m)
    near = parked_cars(10, 8.0, start=20.0)
    det = SimulatedDetector(CAMERA, seed=1)
    times = []
    for k in range(frames):
        dets = det.detect(ground_truth(pose(k), near))
        t0 = time.perf_counter()
        m.add_frame(k, pose(k), dets)
        m.labels_for_frame(k)
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def sequence(frames: int) -> tuple[float, float, int]:
    cars = parked_cars(int(frames / 4) + 40, 8.0, start=10.0)
    det = SimulatedDetector(CAMERA, seed=2)
    dets = [det.detect(ground_truth(pose(k), cars)) for k in range(frames)]
    t0, c0 = time.perf_counter(), time.process_time()
    m = LandmarkMap(CAMERA, MapConfig())
    for k in range(frames):
        m.add_frame(k, pose(k), dets[k])
    for k in range(frames):
        m.labels_for_frame(k)
    return time.perf_counter() - t0, time.process_time() - c0, sum(len(d) for d in dets)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=1000)
    args = parser.parse_args()
    print(
        f"cpu count visible: {os.cpu_count()} (single-threaded Python; numpy BLAS threads: set OMP_NUM_THREADS=1 for one core)"
    )
    small, large = scaling(100), scaling(10_000)
    print("| landmarks in map | ms/frame (median, add_frame + labels) |")
    print("|---:|---:|")
    print(f"| 100 | {small:.2f} |")
    print(f"| 10,000 | {large:.2f} |")
    print(f"ratio 10,000 / 100: {large / small:.2f}×")
    seconds, cpu, n_dets = sequence(args.frames)
    print(
        f"{args.frames}-frame sequence ({n_dets} detections, no images): {seconds:.2f} s "
        f"wall, {cpu:.2f} s CPU ({1000 * seconds / args.frames:.2f} ms/frame; target ≤ 10 s; "
        "CPU time is the figure to trust on a busy machine)"
    )


if __name__ == "__main__":
    main()
