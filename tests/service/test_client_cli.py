"""``selfsup3d upload`` and ``selfsup3d labels`` against a live server."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import httpx

from mapping.contracts.kitti import read_object_labels
from tests.service.conftest import AUTH_A, ROOT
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


def test_upload_in_batches_streams_the_frames_into_a_session(server, tmp_path, camera):
    log = make_log(tmp_path / "drive", camera, 7, seed=4)
    r = _cli("upload", str(log), "--server", server.url, "--batch-size", "3")
    assert r.returncode == 0, r.stderr
    session_id = r.stdout.strip()
    assert "7 frames streamed" in r.stderr
    with httpx.Client(base_url=server.url, headers=AUTH_A) as c:
        session = c.get(f"/v1/sessions/{session_id}").json()
        assert session["frames"] == 7 and session["status"] == "closed"
        assert session["kind"] == "stream" and session["map_revision"] == 7
    r = _cli("upload", str(log), "--server", server.url, "--batch-size", "65")
    assert r.returncode == 2 and "--batch-size" in r.stderr


def test_cli_errors_are_one_line_exit_2(server, tmp_path, camera):
    log = make_log(tmp_path / "drive", camera, 3)
    (log / "times.txt").unlink()
    r = _cli("upload", str(log), "--server", server.url)
    assert r.returncode == 2 and "times.txt" in r.stderr and len(r.stderr.splitlines()) == 1
    r = _cli("labels", "no-such-session", "--out", str(tmp_path / "x"), "--server", server.url)
    assert r.returncode == 2 and "HTTP 404" in r.stderr and len(r.stderr.splitlines()) == 1
    r = _cli("labels", "s", "--out", str(tmp_path / "x"), "--server", "http://127.0.0.1:9")
    assert r.returncode == 2 and "cannot reach" in r.stderr


def _one_line_exit_2(r: subprocess.CompletedProcess) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def test_a_server_that_is_no_url_is_named(tmp_path):
    line = _one_line_exit_2(
        _cli("labels", "s", "--out", str(tmp_path), "--server", "localhost:8000")
    )
    assert "expected a URL like http://" in line and "'localhost:8000'" in line


def test_upload_of_a_missing_folder_says_so(tmp_path):
    line = _one_line_exit_2(
        _cli("upload", str(tmp_path / "nope"), "--server", "http://127.0.0.1:9")
    )
    assert "nope: no such folder" in line and "calib.txt" not in line


def _odometry_layout(tmp_path, camera, n: int) -> Path:
    """What ``selfsup3d synth sequences`` writes: sequences/00/{…} and poses/00.txt."""
    seq = make_log(tmp_path / "odometry" / "sequences" / "00", camera, n, seed=5)
    (tmp_path / "odometry" / "poses").mkdir()
    (seq / "poses.txt").rename(tmp_path / "odometry" / "poses" / "00.txt")
    return seq


def test_upload_of_kitti_odometry_layout_packs_poses_beside_sequences(server, tmp_path, camera):
    seq = _odometry_layout(tmp_path, camera, 5)
    r = _cli("upload", str(seq), "--server", server.url)
    assert r.returncode == 0, r.stderr
    assert "5 frames queued" in r.stderr
    (tmp_path / "odometry" / "poses" / "00.txt").unlink()
    line = _one_line_exit_2(_cli("upload", str(seq), "--server", server.url))
    assert "poses.txt: missing" in line


def test_upload_packs_the_targets_of_symlinked_images(server, tmp_path, camera):
    real = make_log(tmp_path / "real", camera, 4, seed=6)
    linked = tmp_path / "linked"
    (linked / "image_2").mkdir(parents=True)
    for name in ("calib.txt", "poses.txt", "times.txt"):
        (linked / name).symlink_to(real / name)
    for image in (real / "image_2").iterdir():
        (linked / "image_2" / image.name).symlink_to(image)
    r = _cli("upload", str(linked), "--server", server.url)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "labels"
    assert (
        _cli("labels", r.stdout.strip(), "--out", str(out), "--server", server.url).returncode == 0
    )
    assert (out / "image_2" / "000003.png").read_bytes() == (
        real / "image_2" / "000003.png"
    ).read_bytes()


def test_serve_on_a_busy_port_is_one_line(tmp_path, model_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        env = dict(os.environ, SELFSUP3D_API_KEYS="k:t", SELFSUP3D_DATA_DIR=str(tmp_path / "d"))
        r = subprocess.run(
            [sys.executable, "-m", "selfsup3d.cli", "serve", "--port", str(port),
             "--model", str(model_path)],
            cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    line = _one_line_exit_2(r)
    assert f"127.0.0.1:{port}" in line and "in use" in line


def test_unknown_flags_are_named(tmp_path):
    r = _cli("upload", str(tmp_path), "--servr", "http://127.0.0.1:9")
    assert r.returncode == 2 and "unrecognized argument: --servr" in r.stderr
    assert "required" not in r.stderr
