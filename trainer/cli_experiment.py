"""``selfsup3d experiment``: the self-training study (baseline, naive, naive without headings,
proposed, σ, upper).

Examples::

    selfsup3d experiment --preset quick --out runs/experiment        # synthetic world, ~15 min
    selfsup3d experiment --preset full --out runs/full                # bigger machine / GPU
    selfsup3d experiment --data /data/kitti_study --out runs/kitti    # your own data

``--data`` points at a folder holding ``source/`` (KITTI object layout: the labeled set) and,
per split N, ``splitN/target_train/`` and ``splitN/target_eval/`` (KITTI odometry layout:
``sequences/NN/image_2``, ``sequences/NN/calib.txt``, ``poses/NN.txt``); ground truth for the
evaluation and the upper bound in ``ground_truth/NN/label_02.txt`` (KITTI tracking format).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main"]


def build_parser() -> argparse.ArgumentParser:
    from trainer.experiment import PRESETS

    p = argparse.ArgumentParser(prog="selfsup3d experiment", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    p.add_argument("--out", default="runs/experiment", help="output folder")
    p.add_argument("--data", type=Path, help="study data folder (default: synthetic world)")
    p.add_argument("--baseline", type=Path, help="baseline run dir / checkpoint")
    p.add_argument("--splits", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--finetune-epochs", type=int)
    p.add_argument("--threads", type=int)
    return p


def main(argv: list[str]) -> int:
    from trainer.experiment import make_config, run_experiment
    from trainer.report import common_table, summary_table

    args = build_parser().parse_args(argv)
    try:
        cfg = make_config(
            args.preset,
            Path(args.out),
            data=args.data,
            baseline=args.baseline,
            splits=args.splits,
            seed=args.seed,
            finetune_epochs=args.finetune_epochs,
            threads=args.threads,
        )
        if cfg.data is not None and not cfg.data.is_dir():
            raise ValueError(f"--data: {cfg.data} is not a folder")
        if cfg.baseline is not None and not cfg.baseline.exists():
            raise ValueError(f"--baseline: {cfg.baseline} does not exist")
        report = run_experiment(cfg)
    except ValueError as exc:
        print(f"selfsup3d experiment: {exc}", file=sys.stderr)
        return 2
    print(summary_table(report))
    print(common_table(report))
    print(f"full report: {Path(args.out) / 'report.md'}")
    return 0
