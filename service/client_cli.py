"""``selfsup3d upload LOG_DIR --server URL``: upload a drive log and (optionally) wait for it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import httpx

from service.client import Client, ServiceHTTPError
from service.drive_logs import read_drive_log
from service.errors import InvalidInput

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="selfsup3d upload",
        description="Upload a drive log in KITTI odometry layout (image_2/, calib.txt, "
        "poses.txt, times.txt); the service processes it in the background.",
    )
    p.add_argument("log_dir", metavar="LOG_DIR")
    p.add_argument("--server", required=True, help="service URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--api-key", help="bearer key (default: $SELFSUP3D_API_KEY)")
    p.add_argument("--name", default="", help="session name (default: the folder name)")
    p.add_argument("--score-threshold", type=float, default=0.3)
    p.add_argument("--no-wait", action="store_true", help="return once the upload is accepted")
    return p


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    log_dir = Path(args.log_dir)
    try:
        drive_log = read_drive_log(log_dir)  # fail here, before uploading gigabytes
    except InvalidInput as exc:
        print(f"selfsup3d upload: {log_dir / (exc.field or '')}: {exc.message}", file=sys.stderr)
        return 2
    try:
        with Client(args.server, args.api_key) as client:
            session = client.upload_drive_log(log_dir, args.name, args.score_threshold)
            print(f"session {session['id']}: {len(drive_log)} frames queued", file=sys.stderr)
            if not args.no_wait:
                from tqdm import tqdm

                with tqdm(total=len(drive_log), unit="frame", file=sys.stderr) as bar:

                    def progress(s: dict) -> None:
                        bar.update(s["frames"] - bar.n)

                    session = client.wait(session["id"], on_progress=progress)
                if session["status"] == "failed":
                    print(
                        f"selfsup3d upload: processing failed: {session['error']}", file=sys.stderr
                    )
                    return 1
    except ServiceHTTPError as exc:
        print(f"selfsup3d upload: {exc}", file=sys.stderr)
        return 2
    except httpx.HTTPError as exc:
        print(f"selfsup3d upload: cannot reach {args.server}: {exc}", file=sys.stderr)
        return 2
    print(session["id"])
    return 0
