"""Concurrency: sessions streaming in parallel, a model swap mid-stream, one session hit by
many threads at once, and two server processes sharing one store."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from service.client import Client
from tests.service.conftest import (
    AUTH_A,
    CAMERA_JSON,
    ServerProcess,
    det_json,
    image_bytes,
    pose_forward,
    synthetic_stream,
)

N_SESSIONS, N_FRAMES = 4, 12


def test_parallel_sessions_with_a_model_swap(server, model_dir):
    rng = np.random.default_rng(0)
    images = [image_bytes(rng) for _ in range(N_FRAMES)]
    with Client(server.url, "key-a") as admin:
        old = admin.models()["active"]
        new = admin.upload_model(model_dir / "model_v2.onnx")["version"]
        sessions = [admin.create_session(CAMERA_JSON)["id"] for _ in range(N_SESSIONS)]
    swapped = threading.Event()
    results: dict[str, list[dict]] = {s: [] for s in sessions}

    def stream(session_id: str) -> None:
        with Client(server.url, "key-a", retries=0) as c:
            for k in range(N_FRAMES):
                if k == N_FRAMES // 2 and session_id == sessions[0]:
                    c.activate_model(new)
                    swapped.set()
                if k == N_FRAMES - 2:
                    assert swapped.wait(timeout=60)  # the last frames start after the swap
                results[session_id].append(
                    c.add_frame(session_id, k, pose_forward(k), image=images[k])
                )

    with ThreadPoolExecutor(N_SESSIONS) as pool:
        list(pool.map(stream, sessions))  # re-raises any failed request
    assert swapped.is_set()
    for frames in results.values():
        assert [f["index"] for f in frames] == list(range(N_FRAMES))
        versions = [f["model_version"] for f in frames]
        assert set(versions) <= {old, new}
        # once a frame used the new model, no later frame of that session uses the old one
        first_new = versions.index(new) if new in versions else len(versions)
        assert all(v == new for v in versions[first_new:])
        assert versions[-1] == new
        revisions = [f["revision"] for f in frames]
        assert revisions == sorted(set(revisions))
    with Client(server.url, "key-a") as c:
        c.activate_model(old)


def test_one_session_many_threads_is_serialised(server, camera):
    stream = synthetic_stream(camera, 24)
    with Client(server.url, "key-a") as c:
        session_id = c.create_session(CAMERA_JSON)["id"]

    def send(k: int) -> dict:
        with Client(server.url, "key-a", retries=0) as c:
            dets = [det_json(d) for d in stream.detections[k]]
            return c.add_frame(session_id, k, stream.poses[k], detections=dets)

    with ThreadPoolExecutor(6) as pool:
        out = list(pool.map(send, range(24)))
    revisions = sorted(r["revision"] for r in out)
    assert revisions == list(range(1, 25))  # every update applied once, none lost
    with Client(server.url, "key-a") as c:
        assert c.session(session_id)["map_revision"] == 24
        assert c.session(session_id)["frames"] == 24


@pytest.mark.slow
def test_two_processes_share_one_store(server, camera):
    """A second server process on the same data dir: frames of ONE session, alternating
    between the processes from two threads, are all committed exactly once."""
    second = ServerProcess(server.data_dir, server.model).start()
    try:
        stream = synthetic_stream(camera, 20, seed=3)
        session_id = httpx.post(
            f"{server.url}/v1/sessions", json={"camera": CAMERA_JSON}, headers=AUTH_A
        ).json()["id"]

        def send(k: int) -> dict:
            url = (server.url, second.url)[k % 2]
            with Client(url, "key-a", retries=0) as c:
                dets = [det_json(d) for d in stream.detections[k]]
                return c.add_frame(session_id, k, stream.poses[k], detections=dets)

        with ThreadPoolExecutor(4) as pool:
            out = list(pool.map(send, range(20)))
        assert sorted(r["revision"] for r in out) == list(range(1, 21))
        # both processes now serve the same labels
        a = httpx.get(f"{server.url}/v1/sessions/{session_id}/frames/10/labels", headers=AUTH_A)
        b = httpx.get(f"{second.url}/v1/sessions/{session_id}/frames/10/labels", headers=AUTH_A)
        assert a.json() == b.json() and a.json()["revision"] == 20
    finally:
        second.stop()
