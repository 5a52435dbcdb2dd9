"""Do parked cars line up with the road? Measured on real KITTI tracking ground truth.

    python bench/parked_headings.py [--data ../shared/data/kitti_tracking] [--tolerance 10]

For every static car track (its world position strays less than 1 m from its median, as in
``selfsup3d bench-relabel``), its heading in the world (median over its boxes, an axis: a car
and its reverse are the same line) is compared with the camera's direction of travel near it
(the displacement of the camera between the frames 10 either side of the frame where the car is
nearest, on the ground plane). Prints, per sequence and pooled, the share of parked cars whose
axis lies within ``--tolerance`` degrees of the travel direction (or its opposite), the share
within 10° of the perpendicular (cars parked across, in bays), and the median deviation.

This is the question behind an opt-in heading prior for parked cars (issue 14, part 7): only
a share near 1 would let the road direction vouch for a parked car's heading.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mapping.benchmark.relabel_benchmark import moving_tracks
from mapping.contracts.kitti import read_poses, read_tracking_labels
from mapping.geometry.boxes import box_to_world
from mapping.geometry.transforms import yaw_from_rotation
from mapping.labels.road_heading import TRAVEL_HALF_WINDOW, travel_direction

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_tracking"


def _axis_deviation(a: float, b: float) -> float:
    """Angle between two undirected axes on the ground plane, degrees in [0, 90]."""
    d = abs((a - b + np.pi / 2) % np.pi - np.pi / 2)
    return float(np.degrees(d))


def parked_deviations(data: Path, name: str, half_window: int = TRAVEL_HALF_WINDOW) -> list[float]:
    """Axis deviation (degrees) of each parked car of a sequence from the travel direction."""
    poses = read_poses(data / "poses" / f"{name}.txt")
    labels = read_tracking_labels(data / "label_02" / f"{name}.txt")
    moving = moving_tracks(labels, poses)
    tracks: dict[int, list[tuple[int, float, float]]] = {}
    for frame, dets in labels.items():
        if frame >= len(poses):
            continue
        for d in dets:
            if d.type != "Car" or d.track_id is None or d.track_id < 0 or d.track_id in moving:
                continue
            _, R = box_to_world(poses[frame], np.array([d.location]), np.array([d.rotation_y]))
            # World frame = the first camera's: x right, y down, z forward; heading about y.
            yaw = float(yaw_from_rotation(R[0]))
            distance = float(np.linalg.norm(d.location))
            tracks.setdefault(d.track_id, []).append((frame, yaw, distance))
    out = []
    for obs in tracks.values():
        frames = np.array([o[0] for o in obs])
        yaws = np.array([o[1] for o in obs])
        nearest = int(frames[np.argmin([o[2] for o in obs])])
        lo, hi = max(0, nearest - half_window), min(len(poses) - 1, nearest + half_window)
        travel_yaw = travel_direction(poses[lo], poses[hi])  # as the map's prior takes it
        if travel_yaw is None:  # the camera stood still: no direction
            continue
        # A track's heading: the circular median of its axis (doubled angles).
        doubled = np.angle(np.median(np.cos(2 * yaws)) + 1j * np.median(np.sin(2 * yaws)))
        out.append(_axis_deviation(doubled / 2, travel_yaw))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--sequences", default=",".join(f"{i:04d}" for i in range(11)))
    parser.add_argument("--tolerance", type=float, default=10.0, help="degrees")
    args = parser.parse_args()
    if not (args.data / "label_02").is_dir():
        raise SystemExit(f"parked_headings: no KITTI tracking labels under {args.data}")
    tol = args.tolerance
    print(
        f"| sequence | parked cars | within {tol:g}° of travel | across (±10° of 90°) | median ° |"
    )
    print("| --- | ---: | ---: | ---: | ---: |")
    pooled: list[float] = []
    for name in args.sequences.split(","):
        dev = parked_deviations(args.data, name)
        pooled += dev
        if not dev:
            print(f"| {name} | 0 | — | — | — |")
            continue
        d = np.array(dev)
        print(f"| {name} | {len(d)} | {np.mean(d <= tol):.2f} | {np.mean(d >= 80):.2f} | "
              f"{np.median(d):.1f} |")  # fmt: skip
    d = np.array(pooled)
    print(f"| all | {len(d)} | {np.mean(d <= tol):.2f} | {np.mean(d >= 80):.2f} | "
          f"{np.median(d):.1f} |")  # fmt: skip


if __name__ == "__main__":
    main()
