"""Hygiene of the store and the models: no disk leaks, no server paths in answers, and a model
that fails at run time is set aside while the tenant's previous one serves."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from service.client import Client, ServiceHTTPError
from service.config import Settings
from service.errors import Conflict
from service.main import build_services
from service.sessions import FrameInput
from service.store import Store
from tests.service.conftest import (
    CAMERA_JSON,
    ServerProcess,
    image_bytes,
    pose_forward,
)
from tests.service.test_drive_logs import make_log


def _blobs(data_dir) -> set[str]:
    return {p.name for p in (data_dir / "blobs").glob("*/*") if not p.name.startswith(".")}


def test_deleting_a_session_deletes_the_blobs_no_one_else_names(tmp_path, model_path):
    server = ServerProcess(tmp_path / "store", model_path).start()
    rng = np.random.default_rng(0)
    try:
        with Client(server.url, "key-a") as a:
            images = [image_bytes(rng) for _ in range(3)]
            gone = a.create_session(CAMERA_JSON)["id"]
            kept = a.create_session(CAMERA_JSON)["id"]
            for k, image in enumerate(images):
                a.add_frame(gone, k, pose_forward(k), image=image)
            a.add_frame(kept, 0, pose_forward(0), image=images[0])  # the same image
            before = _blobs(server.data_dir)
            a.delete_session(gone)
            after = _blobs(server.data_dir)
            assert len(before - after) == 2  # frames 1 and 2 of the deleted session
            preview = a._request("GET", f"/v1/sessions/{kept}/frames/0/preview")
            assert preview.status_code == 200  # the shared image is still there
            models = {m["sha256"] for m in a.models()["models"]}
            assert models <= after  # a model's blob is never an orphan
    finally:
        server.stop()


def test_leftovers_of_killed_processes_are_swept_at_open(tmp_path):
    store = Store(tmp_path, fsync=False)
    sha = store.put_blob(b"kept image")
    old = time.time() - 2 * 3600
    leftovers = {
        tmp_path / "blobs" / sha[:2] / ".tmp-killed": b"half a blob",
        tmp_path / "uploads" / "killed.archive": b"half an upload",
        tmp_path / "logs" / "orphan" / "calib.txt": b"P2: 1",
    }
    for path, data in leftovers.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        os.utime(path, (old, old))
    os.utime(tmp_path / "logs" / "orphan", (old, old))
    fresh = tmp_path / "blobs" / sha[:2] / ".tmp-live"
    fresh.write_bytes(b"a write in progress")
    # A blob set aside by a deletion that never committed, still named by no row: removed.
    aside = store.blob_path(sha).with_name(f"{'0' * 64}.trash-1-1")
    aside.write_bytes(b"x")
    Store(tmp_path, fsync=False)
    assert not any(p.exists() for p in leftovers)
    assert not (tmp_path / "logs" / "orphan").exists()
    assert fresh.exists() and store.blob_path(sha).exists() and not aside.exists()


def test_a_failed_drive_log_leaves_no_extracted_folder(tmp_path, model_path, camera):
    server = ServerProcess(tmp_path / "store", model_path).start()
    try:
        log_dir = make_log(tmp_path / "log", camera, 4)
        broken = log_dir / "image_2" / "000002.png"
        data = bytearray(broken.read_bytes())
        data[60:200] = bytes(140)  # the header holds, the pixel data does not decode
        broken.write_bytes(bytes(data))
        with Client(server.url, "key-a") as a:
            session = a.upload_drive_log(log_dir)
            done = a.wait(session["id"], timeout=60, poll=0.05)
        assert done["status"] == "failed", done
        assert "000002.png" in done["error"]
        assert list((server.data_dir / "logs").glob("*")) == []
    finally:
        server.stop()


def test_an_unloadable_stored_model_does_not_disclose_paths(tmp_path, model_path, model_dir):
    data_dir = tmp_path / "store"
    server = ServerProcess(data_dir, model_path).start()
    with Client(server.url, "key-a") as a:
        row = a.upload_model(model_dir / "model_v2.onnx", name="v2")
    server.stop()
    blob = Store(data_dir).blob_path(row["sha256"])
    blob.write_bytes(b"no longer a model")
    server.start()
    try:
        with Client(server.url, "key-a") as a:
            with pytest.raises(ServiceHTTPError) as info:
                a.activate_model(row["version"])
        assert info.value.status == 503
        assert str(data_dir) not in str(info.value) and "/" not in info.value.message
    finally:
        server.stop()


class _Broken:
    """Stands in for a loaded model that fails whenever it runs."""

    def __init__(self, version: str):
        self.version = version

    def detect(self, *args, **kwargs):
        raise RuntimeError("a kernel failed")


def test_a_model_failing_at_run_time_is_set_aside_and_the_previous_one_serves(
    tmp_path,
    model_path,
    model_dir,
    camera,
):
    services = build_services(
        Settings(data_dir=tmp_path, model_path=model_path, api_keys="k:t", fsync=False)
    )
    registry, sessions = services.registry, services.sessions
    builtin = registry.active_version("t")
    v2 = registry.upload("t", (model_dir / "model_v2.onnx").read_bytes(), "v2")["version"]
    registry.activate("t", v2)
    registry._cache[v2] = _Broken(v2)  # loaded, and then it fails at run time
    record = sessions.create("t", "s", camera)
    rng = np.random.default_rng(0)
    frame = FrameInput(0, 0.0, pose_forward(0).ravel().tolist(), image_bytes(rng))
    result = sessions.add_frame("t", record.id, frame)
    assert result.model_version == builtin  # this frame too: detected again, not a 500
    assert registry.active_version("t") == builtin
    assert "failed at run time (RuntimeError)" in registry.describe("t", v2)["failure"]
    with pytest.raises(Conflict):
        registry.activate("t", v2)
