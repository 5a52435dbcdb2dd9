"""``selfsup3d upload LOG_DIR --server URL``: upload a drive log and (optionally) wait for it.

``LOG_DIR`` is a drive log in either layout of :func:`service.client.drive_log_files`: the
archive's own (``calib.txt``, ``poses.txt``, ``times.txt``, ``image_2/``), or a KITTI odometry
``sequences/SS`` folder whose poses are ``poses/SS.txt`` beside ``sequences/`` (what
``selfsup3d synth sequences`` and the demo write). Symlinked files are uploaded as their
targets. The log is checked here before anything is sent.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from selfsup3d.command import ArgumentParser, CommandError, command
from service.client import CLIENT_ERRORS, Client, describe_error, drive_log_files
from service.drive_logs import DriveLog, read_drive_log
from service.errors import InvalidInput

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="selfsup3d upload",
        description="Upload a drive log in KITTI odometry layout (image_2/, calib.txt, "
        "poses.txt, times.txt; or a sequences/SS folder with its poses in poses/SS.txt "
        "beside sequences/); the service processes it in the background.",
    )
    p.add_argument("log_dir", metavar="LOG_DIR")
    p.add_argument("--server", required=True, help="service URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--api-key", help="bearer key (default: $SELFSUP3D_API_KEY)")
    p.add_argument("--name", default="", help="session name (default: the folder name)")
    p.add_argument(
        "--score-threshold", type=float, help="detector threshold (default: the service's)"
    )
    p.add_argument("--no-wait", action="store_true", help="return once the upload is accepted")
    return p


def check_drive_log(log_dir: Path) -> DriveLog:
    """Reads the log as the service will (its files under their archive names), so that a
    bad log fails here, before gigabytes are uploaded.

    Raises:
        FileNotFoundError: no such folder.
        CommandError: what the service would refuse, naming the file on disk.
    """
    files = drive_log_files(log_dir)
    with tempfile.TemporaryDirectory() as tmp:
        staged = Path(tmp)
        (staged / "image_2").mkdir()
        for name, path in files.items():
            (staged / name).symlink_to(path)
        try:
            return read_drive_log(staged)
        except InvalidInput as exc:
            field = exc.field or ""
            where = files.get(field, log_dir / field)
            raise CommandError(f"{where}: {exc.message}") from None


@command("selfsup3d upload", errors=CLIENT_ERRORS, describe=describe_error)
def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    log_dir = Path(args.log_dir)
    drive_log = check_drive_log(log_dir)
    with Client(args.server, args.api_key) as client:
        session = client.upload_drive_log(log_dir, args.name, args.score_threshold)
        print(f"session {session['id']}: {len(drive_log)} frames queued", file=sys.stderr)
        if not args.no_wait:
            from tqdm import tqdm

            # A bar on a terminal only (disable=None).
            with tqdm(total=len(drive_log), unit="frame", file=sys.stderr, disable=None) as bar:

                def progress(s: dict) -> None:
                    bar.update(s["frames"] - bar.n)

                session = client.wait(session["id"], on_progress=progress)
            if session["status"] == "failed":
                raise CommandError(f"processing failed: {session['error']}", code=1)
    print(session["id"])
    return 0
