"""``selfsup3d labels SESSION --out DIR --server URL``: download a session's labeled dataset."""

from __future__ import annotations

import argparse
import sys

from mapping.labels.difficulty import DIFFICULTIES
from selfsup3d.command import ArgumentParser, command
from service.client import CLIENT_ERRORS, Client, describe_error

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="selfsup3d labels",
        description="Download a session's labeled dataset in KITTI object layout "
        "(image_2/, label_2/, calib/, manifest.json) into DIR.",
    )
    p.add_argument("session", metavar="SESSION")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--server", required=True, help="service URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--api-key", help="bearer key (default: $SELFSUP3D_API_KEY)")
    p.add_argument(
        "--difficulty",
        choices=list(DIFFICULTIES),
        default="all",
        help="the labels of this KITTI difficulty (each carries truncated and occluded; "
        "default: all)",
    )
    return p


@command("selfsup3d labels", errors=CLIENT_ERRORS, describe=describe_error)
def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    with Client(args.server, args.api_key) as client:
        manifest = client.download_dataset(args.session, args.out, args.difficulty)
    print(
        f"{len(manifest['frames'])} frames at map revision {manifest['revision']} → {args.out}",
        file=sys.stderr,
    )
    return 0
