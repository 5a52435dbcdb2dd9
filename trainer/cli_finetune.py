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
import os
import sys
from pathlib import Path

from service.client import Client, ServiceHTTPError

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
    key = args.api_key or os.environ.get("SELFSUP3D_API_KEY")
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
            pulled = []
            for sid in sessions:
                folder = out / "pulled" / sid
                manifest = client.download_dataset(sid, folder)
                print(
                    f"pulled session {sid}: {len(manifest['frames'])} frames at map revision "
                    f"{manifest['revision']}",
                    file=sys.stderr,
                )
                pulled.append(folder)
            from trainer.cli import build_parser as train_parser
            from trainer.cli import train

            weights = [args.source_weight] * len(sources)
            weights += [args.label_weight / len(pulled)] * len(pulled)
            train_argv = ["--data", ",".join(map(str, [*sources, *pulled]))]
            train_argv += ["--weights", ",".join(f"{w:g}" for w in weights)]
            train_argv += ["--init", args.init, "--out", str(out), "--epochs", str(args.epochs)]
            train_argv += ["--lr", str(args.lr)]
            if args.epoch_size:
                train_argv += ["--epoch-size", str(args.epoch_size)]
            run = train(train_parser().parse_args(train_argv))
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
    except (ValueError, FileNotFoundError, OSError) as exc:
        print(f"selfsup3d finetune: {exc}", file=sys.stderr)
        return 2
    return 0
