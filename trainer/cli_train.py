"""``selfsup3d train``: train the detector on KITTI object layout directories.

Example::

    selfsup3d train --data data/source --config tiny --out runs/tiny
    selfsup3d train --data data/source,data/pulled --weights 1,2 --init runs/tiny --out runs/ft

The run directory gets ``checkpoint.pt`` after every epoch (with the resolved config),
``config.json`` and ``metrics.jsonl``; ``--resume`` continues a run from its checkpoint and
gives the same result as an uninterrupted run. It refuses (exit 2) when the ``--data`` folders
differ from the checkpoint's (their ``manifest.json``, file names or sizes). The training
itself is :func:`trainer.fit.fit`; this module only turns the arguments into its config.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from selfsup3d.command import ArgumentParser, command
from trainer.checkpoint import CHECKPOINT_NAME, load_checkpoint
from trainer.config import PAPER_OPTIM, TrainConfig, get_config
from trainer.engine import NonFiniteLossError
from trainer.fit import Source, fit

__all__ = ["build_parser", "main", "resolve_config", "resolve_sources"]


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="selfsup3d train", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="KITTI object layout dir(s), comma-separated")
    p.add_argument("--weights", help="sampling weight per --data dir, comma-separated")
    p.add_argument(
        "--complete",
        help="per --data dir, comma-separated: 1 = every car is labelled (the default), 0 = "
        "labels are incomplete (self-training labels): its images give no background loss",
    )
    p.add_argument("--config", default="tiny", help="preset: tiny (default) or paper")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--epochs", type=int, help="override the preset's epochs")
    p.add_argument("--epoch-size", type=int, help="images per epoch (default: all, once)")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument(
        "--optim",
        choices=["preset", "paper"],
        default="preset",
        help="paper = Adam 1e-4, batch 8, constant",
    )
    p.add_argument("--viewpoint", choices=["multibin", "sincos"])
    p.add_argument("--input-size", help="network input WxH (multiples of the stride), e.g. 320x96")
    p.add_argument("--seed", type=int)
    p.add_argument("--threads", type=int, help="torch threads (default: the config's)")
    p.add_argument("--workers", type=int, help="DataLoader workers")
    p.add_argument("--init", help="start from this run/checkpoint's weights (fine-tuning)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--val", help="evaluate on this dir after training (and --val-every)")
    p.add_argument("--val-every", type=int, default=0, help="evaluate every N epochs (0 = end)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _split(text: str) -> list[str]:
    return [t for t in (s.strip() for s in text.split(",")) if t]


def resolve_config(args: argparse.Namespace) -> TrainConfig:
    """The run's configuration: the preset with the flags' overrides, or on ``--resume`` of
    a run with a checkpoint, that checkpoint's configuration (``--epochs`` still applies)."""
    checkpoint = Path(args.out) / CHECKPOINT_NAME
    if args.resume and checkpoint.is_file():
        config = load_checkpoint(checkpoint)["config"]
        if args.epochs is not None:
            config.optim.epochs = args.epochs
        return config
    config = get_config(args.config)
    if args.optim == "paper":
        config.optim = dataclasses.replace(PAPER_OPTIM)
    overrides = {"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr}
    config.optim = dataclasses.replace(
        config.optim, **{k: v for k, v in overrides.items() if v is not None}
    )
    if args.viewpoint:
        config.model = dataclasses.replace(config.model, viewpoint=args.viewpoint)
    if args.input_size:
        try:
            width, height = (int(v) for v in args.input_size.lower().split("x"))
        except ValueError:
            raise ValueError(f"--input-size: expected WxH, got {args.input_size!r}") from None
        m = config.model
        # Keep depths normalised to the preset camera's focal length at the new scale.
        scale = min(width / m.input_width, height / m.input_height)
        config.model = dataclasses.replace(
            m, input_width=width, input_height=height, focal_ref=m.focal_ref * scale
        )
        config.model.spec()  # validates the size against the stride
    if args.seed is not None:
        config.seed = args.seed
    if args.threads is not None:
        config.threads = args.threads
    if args.workers is not None:
        config.data = dataclasses.replace(config.data, num_workers=args.workers)
    return config


def resolve_sources(args: argparse.Namespace) -> list[Source]:
    """``--data``, ``--weights`` and ``--complete`` as one :class:`Source` per folder."""
    roots = _split(args.data)
    weights = [float(w) for w in _split(args.weights)] if args.weights else [1.0] * len(roots)
    if len(weights) != len(roots):
        raise ValueError(f"--weights: expected {len(roots)} numbers (one per --data dir)")
    flags = _split(args.complete) if args.complete else ["1"] * len(roots)
    if len(flags) != len(roots) or not set(flags) <= {"0", "1"}:
        raise ValueError(f"--complete: expected {len(roots)} values of 0 or 1 (one per --data dir)")
    return [Source(r, w, c == "1") for r, w, c in zip(roots, weights, flags, strict=True)]


@command("selfsup3d train", errors={NonFiniteLossError: 1})
def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    sources = resolve_sources(args)
    fit(
        resolve_config(args),
        sources,
        args.out,
        init=args.init,
        resume=args.resume,
        epoch_size=args.epoch_size,
        val=args.val,
        val_every=args.val_every,
        progress=not args.no_progress,
    )
    return 0
