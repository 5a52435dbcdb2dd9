"""``selfsup3d upload`` and ``selfsup3d labels`` against a live server."""

from __future__ import annotations

import os
import subprocess
import sys

from mapping.kitti import read_object_labels
from tests.service.conftest import ROOT
from tests.service.test_drive_logs import make_log


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, SELFSUP3D_API_KEY="key-a")
    return subprocess.run(
        [sys.executable, "-m", "selfsup3d.cli", *args],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_upload_then_labels(server, tmp_path, camera):
    log = make_log(tmp_path / "drive", camera, 8, seed=4)
    r = _cli("upload", str(log), "--server", server.url)
    assert r.returncode == 0, r.stderr
    session_id = r.stdout.strip()
    assert len(session_id) == 32 and "8 frames queued" in r.stderr
    out = tmp_path / "labels"
    r = _cli("labels", session_id, "--out", str(out), "--server", server.url)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (out / "image_2").iterdir()) == [f"{k:06d}.png" for k in range(8)]
    for k in range(8):
        read_object_labels(out / "label_2" / f"{k:06d}.txt")  # well-formed KITTI
    assert (out / "calib" / "000007.txt").is_file() and (out / "manifest.json").is_file()


def test_cli_errors_are_one_line_exit_2(server, tmp_path, camera):
    log = make_log(tmp_path / "drive", camera, 3)
    (log / "times.txt").unlink()
    r = _cli("upload", str(log), "--server", server.url)
    assert r.returncode == 2 and "times.txt" in r.stderr and len(r.stderr.splitlines()) == 1
    r = _cli("labels", "no-such-session", "--out", str(tmp_path / "x"), "--server", server.url)
    assert r.returncode == 2 and "HTTP 404" in r.stderr and len(r.stderr.splitlines()) == 1
    r = _cli("labels", "s", "--out", str(tmp_path / "x"), "--server", "http://127.0.0.1:9")
    assert r.returncode == 2 and "cannot reach" in r.stderr
