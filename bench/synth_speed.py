"""Rendering speed of the synthetic world: frames/s of ``write_dataset`` with 1 and 2 workers.

Measures the whole path (world generation, rendering, labels, PNG and label files) at KITTI's
1242×375 by default. The target is ≥ 20 frames/s with 2 workers on a 2-core machine.

    .venv/bin/python bench/synth_speed.py [--frames 64] [--width 1242 --height 375]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import cv2

from trainer.synth import kitti_camera, render_labeled_frame
from trainer.synth.scenes import frame_seed
from trainer.synth.writers import write_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--width", type=int, default=1242)
    parser.add_argument("--height", type=int, default=375)
    parser.add_argument("--domain", default="source")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    camera = kitti_camera(args.width, args.height)
    print(
        f"{args.domain} at {camera.width}×{camera.height}, {args.frames} frames, "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}"
    )
    cv2.setNumThreads(1)
    render_labeled_frame(args.domain, frame_seed(0, 0), camera)  # warm up (templates)
    n = max(8, args.frames // 4)
    start = time.perf_counter()
    cpu = time.process_time()
    for i in range(n):
        render_labeled_frame(args.domain, frame_seed(0, i), camera)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    print(
        f"render_labeled_frame (a street per frame): {1000 * wall / n:.1f} ms/frame wall, "
        f"{1000 * cpu / n:.1f} ms/frame CPU"
    )
    for workers in args.workers:
        with tempfile.TemporaryDirectory() as out:
            start, cpu = time.perf_counter(), time.process_time()
            write_dataset(out, args.domain, args.frames, 0, camera, workers=workers)
            wall, cpu = time.perf_counter() - start, time.process_time() - cpu
        line = (
            f"write_dataset, {workers} worker(s): {args.frames / wall:.1f} frames/s "
            f"({wall:.1f} s wall, including process start-up)"
        )
        if workers == 1:  # in-process: its CPU time is the cost of a frame on an idle core
            ms = 1000 * cpu / args.frames
            line += f"; {ms:.1f} ms CPU/frame = {1000 / ms:.1f} frames/s per idle core"
        print(line)


if __name__ == "__main__":
    main()
