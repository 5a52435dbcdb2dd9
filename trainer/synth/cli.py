"""``selfsup3d synth``: render synthetic KITTI-format datasets, sequences and previews.

Examples::

    selfsup3d synth dataset --domain source --frames 5000 --out data/source --workers 2
    selfsup3d synth dataset --domain target --frames 500 --out data/t --width 621 --height 188
    selfsup3d synth sequences --domain target --count 4 --frames 200 --out data/target_seq
    selfsup3d synth preview --domain source --out sheet.png
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import cv2

from selfsup3d.command import ArgumentParser, CommandError, command
from trainer.synth.domains import DOMAINS, get_domain
from trainer.synth.preview import contact_sheet
from trainer.synth.scenes import kitti_camera
from trainer.synth.writers import write_dataset, write_sequences

__all__ = ["main"]


def _positive(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: not an integer: {text!r}") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name}: expected ≥ 1, got {value}")
        return value

    return parse


def _domain(text: str) -> str:
    try:
        get_domain(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="selfsup3d synth", description="Render synthetic KITTI-format data."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser, out_help: str) -> None:
        p.add_argument(
            "--domain",
            type=_domain,
            default="source",
            help=f"preset: {', '.join(sorted(DOMAINS))}, or NAME@T = T of the way from source",
        )
        p.add_argument("--out", required=True, type=Path, help=out_help)
        p.add_argument("--seed", type=int, default=0, help="seed (same seed → same bytes)")
        p.add_argument("--width", type=_positive("--width"), help="image width (default 1242)")
        p.add_argument("--height", type=_positive("--height"), help="image height (default 375)")

    p = sub.add_parser("dataset", help="labeled frames in the KITTI object layout")
    common(p, "output directory")
    p.add_argument("--frames", type=_positive("--frames"), required=True)
    p.add_argument("--workers", type=_positive("--workers"), default=min(2, os.cpu_count() or 1))
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("sequences", help="drives in the KITTI odometry layout + ground truth")
    common(p, "output directory")
    p.add_argument("--count", type=_positive("--count"), required=True, help="sequences")
    p.add_argument("--frames", type=_positive("--frames"), required=True, help="per sequence")
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--workers", type=_positive("--workers"), default=min(2, os.cpu_count() or 1))
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("preview", help="a PNG contact sheet with the ground-truth boxes")
    common(p, "output PNG file")
    p.add_argument("--count", type=_positive("--count"), default=8, help="frames")
    p.add_argument("--columns", type=_positive("--columns"), default=2)
    return parser


def _camera(args: argparse.Namespace, default=(1242, 375)):
    if (args.width is None) != (args.height is None):
        raise CommandError("--width and --height: give both or neither")
    width, height = (args.width, args.height) if args.width else default
    return kitti_camera(width, height)


@command("selfsup3d synth")
def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    if args.command == "preview":
        camera = _camera(args, (828, 250))
        if args.out.suffix.lower() != ".png":
            raise CommandError(f"--out: expected a .png file, got {str(args.out)!r}")
        sheet = contact_sheet(args.domain, args.count, args.seed, camera, args.columns)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(args.out), sheet):
            raise CommandError(f"--out: cannot write {str(args.out)!r}")
        print(f"wrote {args.out} ({sheet.shape[1]}×{sheet.shape[0]})")
        return 0
    camera = _camera(args)
    if args.out.exists() and not args.out.is_dir():
        raise CommandError(f"--out: {str(args.out)!r} exists and is not a directory")
    if args.command == "dataset":
        manifest = write_dataset(
            args.out,
            args.domain,
            args.frames,
            args.seed,
            camera,
            args.workers,
            progress=not args.no_progress,
        )
        counts = manifest["counts"]
        print(f"wrote {counts['frames']} frames, {counts['cars']} cars to {args.out}")
    else:
        if not args.fps > 0:
            raise CommandError(f"--fps: expected > 0, got {args.fps}")
        manifest = write_sequences(
            args.out,
            args.domain,
            args.count,
            args.frames,
            args.seed,
            camera,
            args.workers,
            args.fps,
            progress=not args.no_progress,
        )
        print(f"wrote {args.count} sequences × {args.frames} frames to {args.out}")
    return 0
