"""``selfsup3d finetune``: pull labeled sessions from the service and fine-tune on them.

Example::

    selfsup3d finetune --from-server http://127.0.0.1:8000 --sessions s1,s2 \\
        --init runs/baseline --source data/source --out runs/ft --export ft.onnx --activate

The API key comes from ``--api-key`` or the ``SELFSUP3D_API_KEY`` environment variable. Each
session's KITTI object-layout dataset is streamed into ``OUT/pulled/<session>/``; the model is
fine-tuned on them mixed with the original labeled set(s), exported, and optionally uploaded
to the service and activated (hot swap).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
from pathlib import Path

from mapping.labels.difficulty import DIFFICULTIES
from selfsup3d.command import ArgumentParser, CommandError, command
from service.client import CLIENT_ERRORS, Client, describe_error
from trainer.finetune import FinetuneConfig, finetune, pull_sessions
from trainer.fit import export

__all__ = ["main"]


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="selfsup3d finetune", description=__doc__.split("\n\n")[0])
    p.add_argument("--from-server", required=True, metavar="URL", help="service base URL")
    p.add_argument("--sessions", required=True, help="session ids, comma-separated")
    p.add_argument("--api-key", help="Bearer key (default: $SELFSUP3D_API_KEY)")
    p.add_argument("--init", required=True, help="run dir / checkpoint to start from")
    p.add_argument("--source", required=True, help="original labeled dir(s), comma-separated")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--epoch-size", type=int, help="images per epoch (default: all)")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--source-weight", type=float, default=1.0)
    p.add_argument("--label-weight", type=float, default=1.0, help="all pulled sets together")
    p.add_argument(
        "--difficulty",
        choices=list(DIFFICULTIES),
        default="all",
        help="pull the labels of this KITTI difficulty (default: all)",
    )
    p.add_argument("--export", help="write the fine-tuned model to this .onnx file")
    p.add_argument("--activate", action="store_true", help="upload --export and activate it")
    return p


def finetune_config(args: argparse.Namespace) -> FinetuneConfig:
    """The fine-tuning settings the flags give."""
    config = FinetuneConfig(
        epoch_size=args.epoch_size,
        source_weight=args.source_weight,
        label_weight=args.label_weight,
    )
    config.train.optim = dataclasses.replace(config.train.optim, epochs=args.epochs, lr=args.lr)
    return config


@command("selfsup3d finetune", errors=CLIENT_ERRORS, describe=describe_error)
def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    key = args.api_key or os.environ.get("SELFSUP3D_API_KEY")  # as Client reads it
    if not key:
        raise CommandError("no API key (--api-key or SELFSUP3D_API_KEY)")
    if args.activate and not args.export:
        raise CommandError("--activate needs --export")
    sessions = [s for s in args.sessions.split(",") if s]
    sources = [s for s in args.source.split(",") if s]
    out = Path(args.out)
    with Client(args.from_server, api_key=key) as client:
        pulled = pull_sessions(client, sessions, out / "pulled", args.difficulty)
        run = finetune(args.init, sources, pulled, out, finetune_config(args))
        if args.export:
            export(run, args.export)
            print(f"wrote {args.export}", file=sys.stderr)
            if args.activate:
                model = client.upload_model(args.export, name=out.name)
                client.activate_model(model["version"])
                print(f"activated model {model['version']}", file=sys.stderr)
    return 0
