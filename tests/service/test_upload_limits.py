"""Frame uploads' bodies are read only once their request holds an admission slot, and within
a deadline: a body that never finishes is a 408 and frees its slot (before, a raw-body PUT
held its whole body in memory with no time limit); a batch's bytes have their own limit."""

from __future__ import annotations

import json
import socket
import time

import httpx
import numpy as np
import pytest

from tests.service.conftest import AUTH_A, CAMERA_JSON
from tests.service.inprocess import serving
from tests.service.test_overload import HeldApp, wait_until

POSE = ",".join(str(v) for v in np.eye(4).ravel()[:12])


def _unfinished(url: str, method: str, path: str, content_type: str) -> socket.socket:
    """A request whose body stops after 100 of the 1 MiB it declares."""
    host, port = url.removeprefix("http://").split(":")
    head = (f"{method} {path} HTTP/1.1\r\nHost: {host}\r\n"
            f"Authorization: {AUTH_A['Authorization']}\r\nContent-Type: {content_type}\r\n"
            f"Content-Length: {1 << 20}\r\n\r\n")  # fmt: skip
    sock = socket.create_connection((host, int(port)))
    sock.sendall(head.encode() + b"x" * 100)
    return sock


def _status(sock: socket.socket, timeout: float) -> tuple[int, dict]:
    sock.settimeout(timeout)
    data = b""
    while b"\r\n\r\n" not in data or not data.rstrip().endswith(b"}"):
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)


@pytest.mark.parametrize(
    ("method", "path", "content_type"),
    [
        ("PUT", "/frames/0?T_world_cam=" + POSE, "image/png"),
        ("POST", "/frames", "multipart/form-data; boundary=xx"),
        ("POST", "/frames/batch?count=2", "multipart/form-data; boundary=xx"),
    ],
)
def test_a_body_that_never_finishes_is_a_408_once_admitted(
    tmp_path, model_path, method, path, content_type
):
    held = HeldApp(tmp_path, model_path, max_inflight=1, max_queue=2, queue_timeout_s=30,
                   body_timeout_s=0.5)  # fmt: skip
    with serving(held.app) as url, httpx.Client(base_url=url, headers=AUTH_A, timeout=30) as c:
        sid = c.post("/v1/sessions", json={"camera": CAMERA_JSON}).json()["id"]
        holder = held.hold(url)
        sock = _unfinished(url, method, f"/v1/sessions/{sid}{path}", content_type)
        wait_until(lambda: held.admission.queued == 1)
        time.sleep(1.0)  # waiting for a slot: its deadline has not started
        assert held.admission.queued == 1
        held.released.set()
        holder.join(timeout=30)
        t0 = time.monotonic()
        status, body = _status(sock, timeout=10)
        assert status == 408 and body["error"]["type"] == "timeout", body
        assert (
            body["error"]["field"] == "body"
            and "SELFSUP3D_BODY_TIMEOUT_S" in body["error"]["message"]
        )
        assert time.monotonic() - t0 < 5
        sock.close()
        wait_until(lambda: held.admission.inflight == 0)
        assert c.get(f"/v1/sessions/{sid}/frames").json()["indices"] == []


def test_a_batch_over_its_byte_limit_is_a_413_naming_it(tmp_path, model_path):
    held = HeldApp(tmp_path, model_path, max_batch_bytes=4096)
    with serving(held.app) as url, httpx.Client(base_url=url, headers=AUTH_A, timeout=30) as c:
        sid = c.post("/v1/sessions", json={"camera": CAMERA_JSON}).json()["id"]
        meta = {"frames": [{"index": 0, "T_world_cam": np.eye(4).ravel().tolist(),
                            "detections": []}]}  # fmt: skip
        files = [("meta", (None, json.dumps(meta))), ("frames[0].image", ("i", b"x" * 5000))]
        r = c.post(f"/v1/sessions/{sid}/frames/batch", params={"count": 1}, files=files)
        assert r.status_code == 413, r.text
        assert "SELFSUP3D_MAX_BATCH_BYTES" in r.json()["error"]["message"]

        def chunks():  # no Content-Length: counted as it streams
            yield b"--xx\r\n"
            yield b"x" * 5000

        r = c.post(f"/v1/sessions/{sid}/frames/batch", params={"count": 1}, content=chunks(),
                   headers={"Content-Type": "multipart/form-data; boundary=xx"})  # fmt: skip
        assert r.status_code == 413, r.text
        files[1] = ("frames[0].image", ("i", b"x" * 10))  # within the limit: a bad image
        r = c.post(f"/v1/sessions/{sid}/frames/batch", params={"count": 1}, files=files)
        assert r.status_code == 422 and r.json()["error"]["field"] == "frames[0].image"
