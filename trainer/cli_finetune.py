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
import logging
import os
import sys
from pathlib import Path

import httpx

from service.client import Client, ServiceHTTPError
from trainer.finetune import finetune, pull_sessions

__all__ = ["main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="selfsup3d finetune", description=__doc__.split("\n\n")[0])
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
    p.add_argument("--export", help="write the fine-tuned model to this .onnx file")
    p.add_argument("--activate", action="store_true", help="upload --export and activate it")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    key = args.api_key or os.environ.get("SELFSUP3D_API_KEY")  # as Client reads it
    if not key:
        print("selfsup3d finetune: no API key (--api-key or SELFSUP3D_API_KEY)", file=sys.stderr)
        return 2
    if args.activate and not args.export:
        print("selfsup3d finetune: --activate needs --export", file=sys.stderr)
        return 2
    sessions = [s for s in args.sessions.split(",") if s]
    sources = [s for s in args.source.split(",") if s]
    out = Path(args.out)
    try:
        with Client(args.from_server, api_key=key) as client:
            pulled = pull_sessions(client, sessions, out / "pulled")
            run = finetune(
                args.init,
                sources,
                pulled,
                out,
                args.epochs,
                lr=args.lr,
                epoch_size=args.epoch_size,
                source_weight=args.source_weight,
                label_weight=args.label_weight,
            )
            if args.export:
                from trainer.cli_export import main as export_main

                if export_main(["--run", str(run), "--out", args.export]) != 0:
                    return 2
                if args.activate:
                    model = client.upload_model(args.export, name=out.name)
                    client.activate_model(model["version"])
                    print(f"activated model {model['version']}", file=sys.stderr)
    except ServiceHTTPError as exc:
        print(f"selfsup3d finetune: service answered {exc}", file=sys.stderr)
        return 2
    except httpx.HTTPError as exc:
        print(f"selfsup3d finetune: cannot reach {args.from_server}: {exc}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, OSError) as exc:
        print(f"selfsup3d finetune: {exc}", file=sys.stderr)
        return 2
    return 0
