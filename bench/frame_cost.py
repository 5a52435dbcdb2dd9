"""The map's cost of one frame against the number of its (fleet-side) detections.

    python bench/frame_cost.py [--sizes 8,32,128,256] [--frames 8]

Two inputs, each N detections a frame, the camera at rest (the worst case: nothing leaves
the neighbourhood):

* ``identical``: N copies of one car (1000 of them once cost 8–17 s a frame over HTTP, as every
  new landmark was tried for a merge against every other one);
* ``spread``: N cars scattered over 40 m × 75 m in front of the camera.

Prints, per input and N, the slowest frame's ``add_frame`` + ``labels_for_frame`` time and
that time per detection. A cost linear in N keeps ms/detection flat as N grows; the service
caps a frame at ``service.schemas.MAX_DETECTIONS``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import make_transform
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig

CAMERA = Camera.from_K(np.array([700.0, 0, 620, 0, 700, 187, 0, 0, 1]), 1242, 375)


def detections(n: int, kind: str, rng: np.random.Generator) -> list[Detection]:
    xs = np.zeros(n) if kind == "identical" else rng.uniform(-20, 20, n)
    zs = np.full(n, 10.0) if kind == "identical" else rng.uniform(5, 80, n)
    return [
        Detection(alpha=0.0, bbox=(600, 150, 680, 220), dims=(1.5, 1.6, 3.9),
                  location=(float(x), 1.6, float(z)), rotation_y=0.0, score=0.9)
        for x, z in zip(xs, zs, strict=True)
    ]  # fmt: skip


def slowest_frame(n: int, kind: str, frames: int) -> float:
    rng = np.random.default_rng(0)
    m = LandmarkMap(CAMERA, MapConfig())
    T_world_cam = make_transform(np.eye(3), np.zeros(3))
    dets = detections(n, kind, rng)
    worst = 0.0
    for k in range(frames):
        start = time.perf_counter()
        m.add_frame(k, T_world_cam, dets)
        m.labels_for_frame(k)
        worst = max(worst, time.perf_counter() - start)
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="8,32,128,256", help="detections a frame")
    parser.add_argument("--frames", type=int, default=8)
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    print("| input | detections | slowest frame (s) | ms / detection |")
    print("| --- | ---: | ---: | ---: |")
    for kind in ("identical", "spread"):
        for n in sizes:
            seconds = slowest_frame(n, kind, args.frames)
            print(f"| {kind} | {n} | {seconds:.3f} | {1000 * seconds / n:.2f} |", flush=True)


if __name__ == "__main__":
    main()
