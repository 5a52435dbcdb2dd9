"""Rendering speed of the synthetic world: frames/s of ``write_dataset`` with 1 and 2 workers.

Measures the whole path (world generation, rendering, labels, PNG and label files) at KITTI's
1242×375 by default, and its parts: rendering alone, PNG encoding alone (the parameters the
writer uses), the start-up of a worker process (interpreter + imports), and the user's command
``selfsup3d synth dataset`` end to end (``--cli``). The target is ≥ 20 frames/s with 2 workers on
a 2-core machine.

    .venv/bin/python bench/synth_speed.py [--frames 64] [--width 1242 --height 375] [--cli 200]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import cv2

from trainer.synth import kitti_camera, render_labeled_frame
from trainer.synth.scenes import frame_seed, render_dataset_frame
from trainer.synth.writers import PNG_PARAMS, write_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--width", type=int, default=1242)
    parser.add_argument("--height", type=int, default=375)
    parser.add_argument("--domain", default="source")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument(
        "--cli", type=int, default=0, help="also time the CLI with this many frames"
    )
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
    images = []
    for i in range(n):
        images.append(render_labeled_frame(args.domain, frame_seed(0, i), camera).image)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    print(
        f"render_labeled_frame (a street per frame): {1000 * wall / n:.1f} ms/frame wall, "
        f"{1000 * cpu / n:.1f} ms/frame CPU"
    )
    start, cpu = time.perf_counter(), time.process_time()
    for i in range(n):
        render_dataset_frame(args.domain, 0, i, camera)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    print(
        f"render_dataset_frame (what write_dataset renders, no writing): {1000 * wall / n:.1f} "
        f"ms/frame wall, {1000 * cpu / n:.1f} ms/frame CPU = {1000 / (1000 * cpu / n):.1f} "
        "frames/s per idle core"
    )
    start, cpu = time.perf_counter(), time.process_time()
    size = sum(len(cv2.imencode(".png", image, PNG_PARAMS)[1]) for image in images)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    print(
        f"PNG encode (writer's parameters): {1000 * wall / n:.1f} ms/frame wall, "
        f"{1000 * cpu / n:.1f} ms/frame CPU, {size / n / 1e6:.2f} MB/frame"
    )
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import trainer.synth.writers"], check=True)
    print(f"worker start-up (interpreter + imports): {time.perf_counter() - start:.2f} s")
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
    if args.cli:
        exe = os.path.join(os.path.dirname(sys.executable), "selfsup3d")
        with tempfile.TemporaryDirectory() as out:
            cmd = [exe, "synth", "dataset", "--domain", args.domain, "--out", out]
            cmd += ["--frames", str(args.cli), "--width", str(args.width)]
            cmd += ["--height", str(args.height), "--no-progress"]
            start = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - start
        print(
            f"selfsup3d synth dataset --frames {args.cli} (default workers): "
            f"{args.cli / wall:.1f} frames/s ({wall:.1f} s wall, command start-up included)"
        )


if __name__ == "__main__":
    main()
