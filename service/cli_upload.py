"""``selfsup3d upload LOG_DIR --server URL``: upload a drive log and (optionally) wait for it.

``LOG_DIR`` is a drive log in either layout of :func:`service.client.drive_log_files`: the
archive's own (``calib.txt``, ``poses.txt``, ``times.txt``, ``image_2/``), or a KITTI odometry
``sequences/SS`` folder whose poses are ``poses/SS.txt`` beside ``sequences/`` (what
``selfsup3d synth sequences`` and the demo write). Symlinked files are uploaded as their
targets. The log is checked here before anything is sent. With ``--batch-size N`` the log's frames
are streamed into a session instead, N per request (each batch one commit, answered with
its frames' labels), rather than uploaded as one archive processed in the background.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from selfsup3d.command import ArgumentParser, CommandError, command
from service.client import CLIENT_ERRORS, Client, Frame, describe_error, drive_log_files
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
    p.add_argument(
        "--batch-size",
        type=int,
        metavar="N",
        help="stream the log's frames into a session, N (1-64) per request and commit, "
        "instead of uploading it as one archive processed in the background",
    )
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


def stream_drive_log(
    client: Client, log_dir: Path, drive_log: DriveLog, name: str, options: dict, batch_size: int
) -> dict:
    """Streams a checked drive log's frames (images + poses) into a new session in batches;
    returns the closed session."""
    files = drive_log_files(log_dir)
    images = {Path(n).stem: path for n, path in files.items() if n.startswith("image_2/")}
    camera = drive_log.camera
    camera_json = {"P": camera.P.ravel().tolist(), "width": camera.width, "height": camera.height}
    session = client.create_session(camera_json, name or log_dir.name, options)
    frames = (
        Frame(k, drive_log.T_world_cam[k], float(drive_log.times[k]),
              images[f"{k:06d}"].read_bytes())
        for k in range(len(drive_log))
    )  # fmt: skip
    from tqdm import tqdm

    with tqdm(total=len(drive_log), unit="frame", file=sys.stderr, disable=None) as bar:
        for _ in client.stream_frames(session["id"], frames, batch_size):
            bar.update(1)
    return client.close_session(session["id"])


@command("selfsup3d upload", errors=CLIENT_ERRORS, describe=describe_error)
def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    log_dir = Path(args.log_dir)
    if args.batch_size is not None and not 1 <= args.batch_size <= 64:
        raise CommandError(f"--batch-size: expected 1 to 64, got {args.batch_size}")
    drive_log = check_drive_log(log_dir)
    with Client(args.server, args.api_key) as client:
        if args.batch_size is not None:
            options = (
                {} if args.score_threshold is None else {"score_threshold": args.score_threshold}
            )
            session = stream_drive_log(client, log_dir, drive_log, args.name, options,
                                       args.batch_size)  # fmt: skip
            print(f"session {session['id']}: {len(drive_log)} frames streamed", file=sys.stderr)
            print(session["id"])
            return 0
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
