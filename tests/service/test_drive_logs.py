"""Drive-log archives: safe extraction, validation, background processing with progress."""

from __future__ import annotations

import io
import tarfile
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest

from mapping.contracts.kitti import write_calib_file, write_poses
from service.client import Client, pack_drive_log
from service.drive_logs import extract_archive, read_drive_log
from service.errors import InvalidInput, TooLarge
from tests.service.conftest import AUTH_A, image_bytes, pose_forward


def make_log(root: Path, camera, n: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    (root / "image_2").mkdir(parents=True)
    for i in range(n):
        (root / "image_2" / f"{i:06d}.png").write_bytes(image_bytes(rng))
    write_calib_file(root / "calib.txt", {"P0": camera.P, "P2": camera.P})
    write_poses(root / "poses.txt", np.stack([pose_forward(0.8 * i) for i in range(n)]))
    (root / "times.txt").write_text("".join(f"{0.1 * i:.6f}\n" for i in range(n)))
    return root


def tar_with(path: Path, members: dict[str, bytes], links: dict[str, str] | None = None) -> Path:
    with tarfile.open(path, "w") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        for name, target in (links or {}).items():
            info = tarfile.TarInfo(name)
            info.type, info.linkname = tarfile.SYMTYPE, target
            tar.addfile(info)
    return path


@pytest.mark.parametrize(
    ("name", "why"),
    [("../evil.txt", r"'\.\.'"), ("/etc/evil.txt", "absolute"), ("a/../../evil.txt", r"'\.\.'")],
)
def test_archive_paths_that_escape_are_refused(tmp_path, name, why):
    archive = tar_with(tmp_path / "a.tar", {"calib.txt": b"P2: 1", name: b"x"})
    with pytest.raises(InvalidInput, match=why) as info:
        extract_archive(archive, tmp_path / "out", 10**6)
    assert info.value.field == "archive"
    assert not (tmp_path / "evil.txt").exists() and not (tmp_path / "out").exists()


def test_symlinks_and_non_archives_are_refused(tmp_path):
    archive = tar_with(tmp_path / "a.tar", {"calib.txt": b"x"}, links={"poses.txt": "/etc/passwd"})
    with pytest.raises(InvalidInput, match="link"):
        extract_archive(archive, tmp_path / "out", 10**6)
    (tmp_path / "b.bin").write_bytes(b"not an archive at all" * 20)
    with pytest.raises(InvalidInput, match="not a tar or zip"):
        extract_archive(tmp_path / "b.bin", tmp_path / "out2", 10**6)


def test_zip_with_dotdot_and_size_limit(tmp_path):
    with zipfile.ZipFile(tmp_path / "a.zip", "w") as zf:
        zf.writestr("calib.txt", "x")
        zf.writestr("../../evil.txt", "x")
    with pytest.raises(InvalidInput, match=r"'\.\.'"):
        extract_archive(tmp_path / "a.zip", tmp_path / "out", 10**6)
    archive = tar_with(tmp_path / "big.tar", {"calib.txt": b"x" * 5000})
    with pytest.raises(TooLarge):
        extract_archive(archive, tmp_path / "out3", 1000)


def test_read_drive_log_names_the_missing_or_bad_file(tmp_path, camera):
    root = make_log(tmp_path / "log", camera, 4)
    assert len(read_drive_log(root)) == 4
    (root / "image_2" / "000002.png").unlink()
    with pytest.raises(InvalidInput, match=r"image_2/000002\.png"):
        read_drive_log(root)
    root = make_log(tmp_path / "log2", camera, 3)
    (root / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(InvalidInput) as info:
        read_drive_log(root)
    assert info.value.field == "times.txt"
    # A short poses.txt beside complete images and times is poses.txt's fault.
    short = make_log(tmp_path / "log3", camera, 3)
    lines = (short / "poses.txt").read_text().splitlines()
    (short / "poses.txt").write_text(lines[0] + "\n")
    with pytest.raises(InvalidInput) as info:
        read_drive_log(short)
    assert info.value.field == "poses.txt" and "1 poses and 3 timestamps" in info.value.message
    # An image beyond the last pose would be dropped without a word: refused instead.
    extra = make_log(tmp_path / "log4", camera, 3)
    (extra / "image_2" / "000003.png").write_bytes((extra / "image_2" / "000002.png").read_bytes())
    with pytest.raises(InvalidInput) as info:
        read_drive_log(extra)
    assert info.value.field == "poses.txt" and "image_2/000003.png" in info.value.message
    (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 2 0\n" * 3)  # R not a rotation
    with pytest.raises(InvalidInput) as info:
        read_drive_log(root)
    assert info.value.field == "poses.txt" and ":1:" in info.value.message
    (root / "poses.txt").unlink()
    with pytest.raises(InvalidInput) as info:
        read_drive_log(root)
    assert info.value.field == "poses.txt"


def test_drive_log_upload_is_processed_in_the_background(server, tmp_path, camera):
    root = make_log(tmp_path / "seq", camera, 12)
    with Client(server.url, api_key="key-a") as client:
        session = client.upload_drive_log(root, name="seq")
        assert session["kind"] == "drive_log" and session["frames_expected"] == 12
        seen = []
        done = client.wait(session["id"], timeout=120, poll=0.05, on_progress=seen.append)
        assert done["status"] == "closed", done
        assert done["frames"] == 12 and done["progress"] == 1.0
        assert all(0.0 <= (s["progress"] or 0.0) <= 1.0 for s in seen)
        info = httpx.get(
            f"{server.url}/v1/sessions/{session['id']}/frames/11", headers=AUTH_A
        ).json()
        assert info["source"] == "model" and abs(info["timestamp"] - 1.1) < 1e-9
        manifest = client.download_dataset(session["id"], tmp_path / "dataset")
        assert manifest["frames"] == list(range(12))
        assert len(list((tmp_path / "dataset" / "label_2").glob("*.txt"))) == 12


@pytest.mark.parametrize("problem", ["dotdot", "missing_poses", "missing_image", "garbage"])
def test_bad_drive_logs_are_4xx_naming_the_problem(server, tmp_path, camera, problem):
    root = make_log(tmp_path / "seq", camera, 3)
    archive = tmp_path / "log.tar"
    if problem == "dotdot":
        tar_with(archive, {"calib.txt": b"P2: 1", "../x": b"1"})
        field = "archive"
    elif problem == "missing_poses":
        (root / "poses.txt").unlink()
        pack_drive_log(root, archive)
        field = "poses.txt"
    elif problem == "missing_image":
        (root / "image_2" / "000001.png").unlink()
        pack_drive_log(root, archive)
        field = "image_2"
    else:
        archive.write_bytes(b"\x00garbage" * 100)
        field = "archive"
    before = httpx.get(f"{server.url}/v1/sessions", headers=AUTH_A).json()["sessions"]
    r = httpx.post(f"{server.url}/v1/logs", headers=AUTH_A, content=archive.read_bytes())
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == field
    after = httpx.get(f"{server.url}/v1/sessions", headers=AUTH_A).json()["sessions"]
    assert after == before  # no session was created
    assert not any((server.data_dir / "uploads").iterdir())  # the upload was cleaned up
    logs = server.data_dir / "logs"
    assert not logs.exists() or not any(logs.iterdir())
