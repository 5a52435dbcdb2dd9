"""``selfsup3d experiment``: the self-training study (baseline, naive, naive without headings,
proposed, σ, upper).

Examples::

    selfsup3d experiment --preset quick --out runs/experiment        # synthetic world
    selfsup3d experiment --preset smoke --out /tmp/smoke              # a check that it runs: 1–3 min
    selfsup3d experiment --preset full --out runs/full                # bigger machine / GPU
    selfsup3d experiment --data /data/kitti_study --out runs/kitti    # your own data

Presets: ``quick`` (the README's ``make demo``: 2 splits of 3 + 3 rendered target sequences ×
80 frames, 400 source images, fine-tuning the shipped baseline), ``full`` (about 10× the data,
the baseline trained here: for a bigger machine or a GPU), ``smoke`` (one split, 24 source
images, one 16-frame sequence, one epoch: a check that the whole loop runs, not a result).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from selfsup3d.command import ArgumentParser, command

__all__ = ["build_parser", "main"]

DATA_LAYOUT = """\
--data DIR layout (without --data, the synthetic world is rendered into OUT/data, laid out so):
  DIR/source/                       the labeled set, KITTI object layout:
                                    image_2/NNNNNN.png, label_2/NNNNNN.txt, calib/NNNNNN.txt
  DIR/splitN/target_train/          per split N = 0, 1, ...: the unlabeled sequences,
  DIR/splitN/target_eval/           and the held-out ones, each in KITTI odometry layout:
      sequences/SS/image_2/NNNNNN.png, sequences/SS/calib.txt (P2), sequences/SS/times.txt,
      poses/SS.txt (T_world_cam of camera 0 per frame, 12 numbers a line)
      ground_truth/SS/label_02.txt  KITTI tracking labels: needed in target_eval/ (evaluation)
                                    and, in target_train/, for the upper bound and label quality
"""


def build_parser(prog: str = "selfsup3d experiment") -> argparse.ArgumentParser:
    from trainer.experiment import PRESETS

    p = ArgumentParser(
        prog=prog,
        description=__doc__.split("\n\n")[0].replace("``", ""),
        epilog=__doc__.split("\n\n", 2)[2].replace("``", "") + "\n" + DATA_LAYOUT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--preset",
        default="quick",
        choices=sorted(PRESETS),
        help="quick, full or smoke (default: %(default)s)",
    )
    p.add_argument("--out", default="runs/experiment", help="output folder (default: %(default)s)")
    p.add_argument(
        "--data", type=Path, help="study data folder, laid out as below (default: synthetic world)"
    )
    p.add_argument("--baseline", type=Path, help="baseline run dir / checkpoint")
    p.add_argument("--splits", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--finetune-epochs", type=int)
    p.add_argument("--threads", type=int)
    return p


def run(args: argparse.Namespace) -> int:
    """Runs the study the parsed arguments describe and prints its tables."""
    from trainer.experiment import make_config, run_experiment
    from trainer.report import common_table, split_gap_table, summary_table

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
    if cfg.baseline.path is not None and not cfg.baseline.path.exists():
        raise ValueError(f"--baseline: {cfg.baseline.path} does not exist")
    report = run_experiment(cfg)
    print(summary_table(report))
    print(split_gap_table(report))
    print(common_table(report))
    print(f"full report: {Path(args.out) / 'report.md'}")
    return 0


@command("selfsup3d experiment")
def main(argv: list[str]) -> int:
    return run(build_parser().parse_args(argv))
