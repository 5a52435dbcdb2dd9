"""Does data-parallel training (torchrun, 2 processes, gloo) give an equivalent model?

The batch retraining of the self-training loop fine-tunes a trained model, so by default every
run here starts from the shipped baseline (``--init``; ``--init none`` trains from scratch).
The same data and recipe are trained in one process with several seeds (their spread is the
run-to-run noise) and in two processes under torchrun with several seeds; each model is
evaluated on the same held-out images. Printed: AP, AbsRel, MedErr and training images/s per
run, the spread of each group, and whether the two-process results lie within the
one-process noise band (min − spread … max + spread).

    .venv/bin/python bench/ddp_equivalence.py --frames 600 --epochs 2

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
SHIPPED = ROOT / "trainer" / "assets" / "baseline_tiny.pt"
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
    p.add_argument("--init", default=str(SHIPPED), help="starting checkpoint ('none': scratch)")
    p.add_argument("--lr", type=float, default=3e-4, help="learning rate (fine-tuning)")
    p.add_argument("--seeds", default="0,1,2", help="seeds of the one-process runs")
    p.add_argument("--seeds-ddp", default="0,1", help="seeds of the two-process runs")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    train, val = _datasets(args)
    rows = _train_and_evaluate(args, train, val)
    _report(rows)
    return 0


def _datasets(args) -> tuple[Path, Path]:
    """The training and validation folders: given, or rendered once into ``--out``."""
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
    return train, val


def _train_and_evaluate(args, train: Path, val: Path) -> list[tuple]:
    """(group, seed, AP, AbsRel, MedErr, train img/s) of each run (trained once, then kept)."""
    py = sys.executable
    common = ["train", "--data", str(train), "--epochs", str(args.epochs), "--no-progress"]
    common += ["--lr", str(args.lr)]
    if args.init != "none":
        common += ["--init", args.init]
    torchrun = [py, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    runs = [("1 process", [py, "-m", "selfsup3d.cli"], int(x)) for x in args.seeds.split(",")]
    runs += [("2 processes", [*torchrun, "-m", "selfsup3d.cli"], int(x))
             for x in args.seeds_ddp.split(",")]  # fmt: skip
    rows = []
    for group, launcher, seed in runs:
        out = args.out / f"{group.replace(' ', '_')}_s{seed}"
        if not (out / "checkpoint.pt").is_file():
            cmd = [*launcher, *common, "--out", str(out), "--seed", str(seed)]
            run([*cmd, "--threads", str(args.threads)], env={"OMP_NUM_THREADS": "1"})
        log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
        speed = sum(r["images"] for r in log) / sum(r["seconds"] for r in log)
        run(
            [py, "-m", "selfsup3d.cli", "eval", "--model", str(out), "--data", str(val),
             "--out", str(out / "eval"), "--threads", str(args.threads),
             "--score-threshold", str(args.score_threshold)]
        )  # fmt: skip
        ev = json.loads((out / "eval" / "eval.json").read_text())
        metrics = (ev["ap"], ev["depth"]["abs_rel"], ev["viewpoint"]["med_err_deg"])
        rows.append((group, seed, *metrics, speed))

    return rows


def _report(rows: list[tuple]) -> None:
    """The table, each metric's noise band over the one-process seeds, and the verdict."""

    def fmt(value, digits: int) -> str:
        return "–" if value is None else f"{value:.{digits}f}"  # None: no match at the threshold

    print("\n| run | seed | AP | AbsRel | MedErr (°) | train img/s |")
    print("|---|---:|---:|---:|---:|---:|")
    for group, seed, ap, absrel, med, speed in rows:
        print(
            f"| {group} | {seed} | {fmt(ap, 3)} | {fmt(absrel, 3)} | {fmt(med, 2)} | {speed:.1f} |"
        )
    print()
    names, digits = ("AP", "AbsRel", "MedErr"), (3, 3, 2)
    one = [r for r in rows if r[0] == "1 process"]
    two = [r for r in rows if r[0] == "2 processes"]
    verdicts = []
    for k, (name, d) in enumerate(zip(names, digits, strict=True)):
        a = [r[2 + k] for r in one if r[2 + k] is not None]
        b = [r[2 + k] for r in two if r[2 + k] is not None]
        if len(a) < 2 or not b:
            print(f"{name}: not enough finite results")
            continue
        spread = max(a) - min(a)
        lo, hi = min(a) - spread, max(a) + spread
        inside = all(lo <= x <= hi for x in b)
        verdicts.append(inside)
        print(
            f"{name}: 1 process {fmt(min(a), d)}–{fmt(max(a), d)} (spread {fmt(spread, d)}), "
            f"2 processes {', '.join(fmt(x, d) for x in b)} → "
            f"{'within' if inside else 'OUTSIDE'} the noise band [{fmt(lo, d)}, {fmt(hi, d)}]"
        )
    s1 = sum(r[5] for r in one) / max(len(one), 1)
    s2 = sum(r[5] for r in two) / max(len(two), 1)
    print(f"training speed: 1 process {s1:.1f} img/s, 2 processes {s2:.1f} img/s ({s2 / s1:.2f}×)")
    print("equivalent" if verdicts and all(verdicts) else "NOT shown equivalent")


if __name__ == "__main__":
    raise SystemExit(main())
