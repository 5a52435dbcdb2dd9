"""A plain tracking-by-detection baseline, timed against ``relabel`` on the same detections.

    python bench/tracking_baseline.py [--split heldout] [--noise default] [--seed 0]
        [--config fields.json]  # MapConfig fields over the benchmark's, for relabel

The baseline (issue 14 part 5) is what a tracker without the map's machinery does: each
frame's detections (score ≥ the map's ``score_threshold``) go to world-frame tracks by a
Hungarian assignment (:func:`scipy.optimize.linear_sum_assignment`) on 3D distance, gated at
``gate_abs + gate_rel · depth`` metres; unassigned detections start tracks. A track's pose is
the score-weighted mean of its observations (position, dimensions; heading: the weighted
circular mean of the doubled yaw, pointed the way most observations point). No motion model,
no appearance, no merging. A track with at least ``min_hits`` observations, one scoring at
least ``confirm_score``, labels every frame of its observed span within ``max_gap`` frames of
an observation, at its fused pose, where that pose projects into the image.

Both run in one process, one sequence after the other, on the same detections (no images):
the baseline (associate + fuse every frame, then label every frame) and
:class:`mapping.landmark_map.LandmarkMap` with the benchmark's configuration (``add_frame`` and
``labels_for_frame``). CPU time is :func:`time.process_time`; quality is recall/precision of
moderate cars at 2D IoU 0.5 (:mod:`mapping.evaluation.metrics`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from mapping.benchmark.relabel_benchmark import (
    BENCH_CONFIG,
    DEFAULT_DATA,
    SPLITS,
    available_sequences,
    image_sizes,
)
from mapping.benchmark.simulate import NOISE_MODELS, drive_detections
from mapping.contracts.detections import Detection
from mapping.contracts.kitti import read_poses, read_projection, read_tracking_labels
from mapping.evaluation import metrics
from mapping.geometry.boxes import box_to_world
from mapping.geometry.camera import Camera
from mapping.geometry.reprojection import project_landmarks
from mapping.geometry.transforms import alpha_from_rotation_y, rot_y, yaw_from_rotation
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig


@dataclass
class Track:
    """One baseline track: its observations in the world frame (rows appended per frame)."""

    frames: list[int] = field(default_factory=list)
    weights: list[float] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    yaws: list[float] = field(default_factory=list)
    dims: list[tuple[float, float, float]] = field(default_factory=list)
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def add(self, frame: int, weight: float, position: np.ndarray, yaw: float, dims) -> None:
        self.frames.append(frame)
        self.weights.append(weight)
        self.positions.append(position)
        self.yaws.append(yaw)
        self.dims.append(dims)
        w = np.asarray(self.weights)
        self.position = np.average(np.asarray(self.positions), axis=0, weights=w)

    def pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(location (3,), R_world_obj (3, 3), dims (3,)): the weighted means."""
        w, yaw = np.asarray(self.weights), np.asarray(self.yaws)
        axis = 0.5 * math.atan2(w @ np.sin(2 * yaw), w @ np.cos(2 * yaw))
        if w @ np.cos(yaw - axis) < 0:  # most observations point the other way
            axis += math.pi
        dims = np.average(np.asarray(self.dims), axis=0, weights=w)
        return self.position, rot_y(axis), dims


@dataclass
class Baseline:
    """The baseline tracker (see the module docstring)."""

    camera: Camera
    score_threshold: float = 0.3
    gate_abs: float = 2.0  # metres
    gate_rel: float = 0.15  # metres per metre of depth (~2σ of the default depth noise)
    min_hits: int = 5
    confirm_score: float = 0.7
    max_gap: int = 10
    tracks: list[Track] = field(default_factory=list)
    poses: dict[int, np.ndarray] = field(default_factory=dict)

    def add_frame(self, index: int, T_world_cam: np.ndarray, detections: list[Detection]):
        self.poses[index] = T_world_cam
        dets = [d for d in detections if (d.score or 0.0) >= self.score_threshold]
        if not dets:
            return
        loc_cam = np.array([d.location for d in dets])
        loc_w, R_w = box_to_world(T_world_cam, loc_cam, np.array([d.rotation_y for d in dets]))
        yaw_w = np.atleast_1d(yaw_from_rotation(R_w))
        assigned: dict[int, int] = {}
        if self.tracks:
            positions = np.array([t.position for t in self.tracks])
            dist = np.linalg.norm(loc_w[:, None, :] - positions[None], axis=2)  # (N, M)
            gate = (self.gate_abs + self.gate_rel * loc_cam[:, 2])[:, None]
            cost = np.where(dist <= gate, dist, 1e6)
            for i, j in zip(*linear_sum_assignment(cost), strict=True):
                if cost[i, j] < 1e6:
                    assigned[int(i)] = int(j)
        for i, d in enumerate(dets):
            if i not in assigned:
                self.tracks.append(Track())
                assigned[i] = len(self.tracks) - 1
            track = self.tracks[assigned[i]]
            track.add(index, float(d.score or 1.0), loc_w[i], float(yaw_w[i]), d.dims)

    def labels_for_frame(self, index: int) -> list[Detection]:
        T_world_cam = self.poses[index]
        chosen = []
        for t in self.tracks:
            if len(t.frames) < self.min_hits or max(t.weights) < self.confirm_score:
                continue
            if not t.frames[0] <= index <= t.frames[-1]:
                continue
            k = int(np.searchsorted(t.frames, index))
            gap = min(abs(t.frames[min(k, len(t.frames) - 1)] - index),
                      abs(t.frames[max(k - 1, 0)] - index))  # fmt: skip
            if gap <= self.max_gap:
                chosen.append(t.pose())
        if not chosen:
            return []
        loc, R, dims = (np.array(x) for x in zip(*chosen, strict=True))
        proj = project_landmarks(self.camera, T_world_cam, loc, R, dims, 1.0)
        out = []
        for i in np.flatnonzero(proj.visible):
            x = proj.location_cam[i]
            ry = float(proj.rotation_y[i])
            out.append(
                Detection(
                    alpha=float(alpha_from_rotation_y(ry, x[0], x[2])),
                    bbox=tuple(float(v) for v in proj.boxes[i]),
                    dims=tuple(float(v) for v in dims[i]),
                    location=tuple(float(v) for v in x),
                    rotation_y=ry,
                    score=1.0,
                )
            )
        return out


def run(
    data: Path, names: list[str], noise_name: str, seed: int, config: MapConfig = BENCH_CONFIG
) -> str:
    noise = NOISE_MODELS[noise_name]
    sizes = image_sizes(data)
    cpu = {"baseline": 0.0, "relabel": 0.0}
    frames: dict[str, list] = {"baseline": [], "relabel": []}
    n_frames = 0
    for name in names:
        camera = Camera.from_P(read_projection(data / "calib" / f"{name}.txt"), *sizes[name])
        poses = read_poses(data / "poses" / f"{name}.txt")
        gt = read_tracking_labels(data / "label_02" / f"{name}.txt")
        detections = drive_detections(camera, poses, gt, noise, seed * 1000 + int(name))
        if noise.trajectory is not None:  # the map's poses; the camera saw with the true ones
            poses = noise.trajectory.apply(poses, np.random.default_rng([seed, int(name), 1]))
        n_frames += len(poses)
        for method in ("baseline", "relabel"):
            start = time.process_time()
            if method == "baseline":
                tracker = Baseline(camera, BENCH_CONFIG.association.score_threshold)
            else:
                tracker = LandmarkMap(camera, config)
            for k, T in enumerate(poses):
                tracker.add_frame(k, T, detections[k])
            labels = [tracker.labels_for_frame(k) for k in range(len(poses))]
            cpu[method] += time.process_time() - start
            frames[method] += [(labels[k], gt.get(k, [])) for k in range(len(poses))]
        print(f"sequence {name}: {len(poses)} frames", file=sys.stderr)
    lines = [
        f"Noise model {noise_name}; sequences {','.join(names)}; {n_frames} frames; one process.",
        "",
        "| method | CPU s | ms/frame | recall | precision |",
        "|---|---:|---:|---:|---:|",
    ]
    for method in ("baseline", "relabel"):
        ev = metrics.evaluate(frames[method])
        lines.append(
            f"| {method} | {cpu[method]:.2f} | {1000 * cpu[method] / n_frames:.2f} | "
            f"{ev.recall:.3f} | {ev.precision:.3f} |"
        )
    lines.append(f"\nrelabel / baseline CPU time: {cpu['relabel'] / cpu['baseline']:.2f}x")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="kitti_tracking folder")
    parser.add_argument("--split", choices=tuple(SPLITS), default="heldout")
    parser.add_argument("--noise", choices=tuple(NOISE_MODELS), default="default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--config", type=Path, help="MapConfig fields (JSON) over BENCH_CONFIG")
    args = parser.parse_args(argv)
    names = available_sequences(args.data, None, SPLITS[args.split])
    config = BENCH_CONFIG
    if args.config:
        config = config.updated(json.loads(args.config.read_text()))
    print(run(args.data, names, args.noise, args.seed, config))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
