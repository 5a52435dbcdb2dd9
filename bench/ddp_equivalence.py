"""Does data-parallel training (torchrun, 2 processes, gloo) give an equivalent model?

Trains the same preset on the same data three times — one process (seed 0), one process
(seed 1: the run-to-run noise), two processes under torchrun (seed 0) — evaluates each on the
same held-out images and prints AP, AbsRel, MedErr and the training speed of each.

    .venv/bin/python bench/ddp_equivalence.py --frames 600 --epochs 3

Renders the data with the synthetic world unless --train/--val are given.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run(cmd: list[str], env: dict | None = None) -> None:
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True, env={**os.environ, **(env or {})})


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("/tmp/ddp_bench"))
    p.add_argument("--train", type=Path, help="KITTI object dir (default: render source)")
    p.add_argument("--val", type=Path, help="KITTI object dir (default: render source)")
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--threads", type=int, default=2, help="cores in total for each run")
    p.add_argument("--score-threshold", type=float, default=0.3, help="eval operating point")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    train, val = args.train, args.val
    if train is None or val is None:
        train, val = args.out / "train", args.out / "val"
        for folder, frames, seed in ((train, args.frames, 0), (val, 200, 99)):
            if not (folder / "manifest.json").is_file():
                run(
                    [
                        py,
                        "-m",
                        "selfsup3d.cli",
                        "synth",
                        "dataset",
                        "--domain",
                        "source",
                        "--frames",
                        str(frames),
                        "--seed",
                        str(seed),
                        "--out",
                        str(folder),
                        "--width",
                        "636",
                        "--height",
                        "192",
                        "--workers",
                        "2",
                    ]
                )
    common = ["train", "--data", str(train), "--epochs", str(args.epochs), "--no-progress"]
    runs = {
        "1 process, seed 0": ([py, "-m", "selfsup3d.cli"], 0, args.threads),
        "1 process, seed 1": ([py, "-m", "selfsup3d.cli"], 1, args.threads),
        "2 processes (torchrun), seed 0": (
            [
                py,
                "-m",
                "torch.distributed.run",
                "--standalone",
                "--nproc_per_node",
                "2",
                "-m",
                "selfsup3d.cli",
            ],
            0,
            args.threads,
        ),
    }
    rows = []
    for name, (launcher, seed, threads) in runs.items():
        out = args.out / name.split(",")[0].replace(" ", "_").replace("(", "").replace(")", "")
        out = out.with_name(out.name + f"_s{seed}")
        if not (out / "checkpoint.pt").is_file():
            run(
                [
                    *launcher,
                    *common,
                    "--out",
                    str(out),
                    "--seed",
                    str(seed),
                    "--threads",
                    str(threads),
                ],
                env={"OMP_NUM_THREADS": "1"},
            )
        log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
        speed = sum(r["images"] for r in log) / sum(r["seconds"] for r in log)
        run(
            [
                py,
                "-m",
                "selfsup3d.cli",
                "eval",
                "--model",
                str(out),
                "--data",
                str(val),
                "--out",
                str(out / "eval"),
                "--threads",
                str(args.threads),
                "--score-threshold",
                str(args.score_threshold),
            ]
        )
        ev = json.loads((out / "eval" / "eval.json").read_text())
        rows.append((name, ev["ap"], ev["depth"]["abs_rel"], ev["viewpoint"]["med_err_deg"], speed))
    print("\n| run | AP | AbsRel | MedErr (°) | train img/s |")
    print("|---|---:|---:|---:|---:|")

    def fmt(value, digits: int) -> str:
        return "–" if value is None else f"{value:.{digits}f}"  # None: no match at the threshold

    def delta(a, b):
        return None if a is None or b is None else abs(a - b)

    for name, ap, absrel, med, speed in rows:
        print(f"| {name} | {fmt(ap, 3)} | {fmt(absrel, 3)} | {fmt(med, 1)} | {speed:.1f} |")
    for title, other in (("seed 0 vs seed 1 (noise)", rows[1]), ("1 vs 2 processes", rows[2])):
        d = [delta(rows[0][k], other[k]) for k in (1, 2, 3)]
        print(f"|Δ| {title}: AP {fmt(d[0], 3)}, AbsRel {fmt(d[1], 3)}, MedErr {fmt(d[2], 1)}°")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
