"""Overload: a bounded admission queue (503 + Retry-After beyond it), /healthz and /readyz
answered under any load, and no work for a client that left while its request waited.

The deterministic cases run the real app in an in-process uvicorn server with one extra
test route that holds the only admission slot for as long as the test wants; the flood runs
against a live server process with tiny limits.
"""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time

import httpx
import numpy as np
import pytest

from service.admission import Admission, ClientGone, Shed
from tests.service.conftest import (
    AUTH_A,
    CAMERA_JSON,
    ServerProcess,
    image_bytes,
    pose_forward,
)
from tests.service.inprocess import make_app, serving


def error_of(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"type", "field", "message"}, body
    return body["error"]


def assert_shed(r: httpx.Response) -> None:
    assert error_of(r, 503)["type"] == "overloaded"
    assert int(r.headers["Retry-After"]) >= 1


def frame_request(url: str, sid: str, index: int, image: bytes | None = None) -> httpx.Request:
    meta = {"index": index, "T_world_cam": pose_forward(float(index)).ravel().tolist()}
    if image is None:
        meta["detections"] = []
    files = {"image": ("i.png", image, "image/png")} if image is not None else None
    return httpx.Request(
        "POST",
        f"{url}/v1/sessions/{sid}/frames",
        data={"meta": json.dumps(meta)},
        files=files,
        headers=AUTH_A,
    )


def wait_until(condition, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def test_admission_is_fifo_bounded_and_a_cancelled_waiter_leaves_no_trace():
    async def job_gone(gate: Admission) -> None:
        async def gone() -> bool:
            return True

        async with gate.slot(gone=gone):
            raise AssertionError("a gone client's work must not run")

    async def main() -> None:
        gate = Admission(max_inflight=1, max_queue=3, queue_timeout_s=5.0)
        order: list[str] = []
        release = asyncio.Event()

        async def job(name: str, hold: bool = False) -> None:
            async with gate.slot():
                order.append(name)
                if hold:
                    await release.wait()

        first = asyncio.create_task(job("first", hold=True))
        await asyncio.sleep(0.01)
        waiters = [asyncio.create_task(job(name)) for name in ("b", "c")]
        doomed = asyncio.create_task(job("doomed"))
        await asyncio.sleep(0.01)
        assert (gate.inflight, gate.queued) == (1, 3)
        with pytest.raises(Shed) as shed:  # the queue is full: refused at once
            async with gate.slot():
                pass
        assert shed.value.reason == "queue_full" and shed.value.retry_after_s >= 1
        doomed.cancel()
        await asyncio.sleep(0.01)
        assert gate.queued == 2
        gone = asyncio.create_task(job_gone(gate))
        await asyncio.sleep(0.2)
        assert gone.done() and isinstance(gone.exception(), ClientGone)
        release.set()
        await asyncio.gather(first, *waiters)
        assert order == ["first", "b", "c"]
        assert (gate.inflight, gate.queued) == (0, 0)

    asyncio.run(main())


class HeldApp:
    """The real app plus ``GET /test/hold``, which takes an admission slot and keeps it until
    :meth:`release`."""

    def __init__(self, tmp_path, model_path, **settings):
        self.app = make_app(tmp_path, model_path, **settings)
        self.released = threading.Event()
        app, released = self.app, self.released

        @app.get("/test/hold")
        async def hold() -> dict:
            async with app.state.admission.slot():
                while not released.is_set():
                    await asyncio.sleep(0.01)
            return {"held": True}

    @property
    def admission(self):
        return self.app.state.admission

    def dropped(self, reason: str) -> float:
        registry = self.app.state.services.metrics.registry
        value = registry.get_sample_value("selfsup3d_requests_dropped_total", {"reason": reason})
        return value or 0.0

    def hold(self, url: str) -> threading.Thread:
        thread = threading.Thread(target=lambda: httpx.get(url + "/test/hold", timeout=60))
        thread.start()
        wait_until(lambda: self.admission.inflight == 1)
        return thread


def send_and_abandon(request: httpx.Request) -> socket.socket:
    """Sends the whole request on a raw socket (the caller closes it: the client leaves)."""
    head = f"{request.method} {request.url.raw_path.decode()} HTTP/1.1\r\n"
    head += "".join(f"{k}: {v}\r\n" for k, v in request.headers.items()) + "\r\n"
    sock = socket.create_connection((request.url.host, request.url.port))
    sock.sendall(head.encode() + request.read())
    return sock


def test_full_queue_sheds_at_once_and_a_gone_client_is_not_committed(tmp_path, model_path):
    held = HeldApp(tmp_path, model_path, max_inflight=1, max_queue=1, queue_timeout_s=60)
    with serving(held.app) as url, httpx.Client(base_url=url, headers=AUTH_A, timeout=60) as c:
        sid = c.post("/v1/sessions", json={"camera": CAMERA_JSON}).json()["id"]
        holder = held.hold(url)

        # frame 0 waits for the slot; its client leaves: it is dropped, never run
        sock = send_and_abandon(frame_request(url, sid, 0))
        wait_until(lambda: held.admission.queued == 1)
        sock.close()
        wait_until(lambda: held.dropped("client_gone") == 1 and held.admission.queued == 0)

        # frame 1 waits (the queue holds one); frame 2 and a preview find the queue full
        answers: list[httpx.Response] = []
        waiter = threading.Thread(target=lambda: answers.append(c.send(frame_request(url, sid, 1))))
        waiter.start()
        wait_until(lambda: held.admission.queued == 1)
        t0 = time.monotonic()
        assert_shed(c.send(frame_request(url, sid, 2)))
        assert_shed(c.get(f"/v1/sessions/{sid}/frames/1/preview"))
        assert_shed(c.get(f"/v1/sessions/{sid}/map"))
        assert_shed(c.get(f"/v1/sessions/{sid}/labels"))  # a drive's labels at once too
        assert time.monotonic() - t0 < 2.0  # refused at once, not after waiting
        for path in ("/healthz", "/readyz"):  # answered while every slot is taken
            t0 = time.monotonic()
            assert httpx.get(url + path, timeout=5).status_code == 200
            assert time.monotonic() - t0 < 0.5
        assert c.get(f"/v1/sessions/{sid}/frames").json()["indices"] == []  # light: not gated

        held.released.set()
        holder.join(timeout=30)
        waiter.join(timeout=30)
        assert answers[0].status_code == 200, answers[0].text
        assert c.get(f"/v1/sessions/{sid}/frames").json()["indices"] == [1]
        assert held.dropped("queue_full") == 4
        text = c.get("/metrics").text
        assert 'selfsup3d_requests_dropped_total{reason="client_gone"} 1.0' in text
        assert held.admission.inflight == 0 and held.admission.queued == 0


def test_a_request_that_waited_too_long_is_503_and_not_run(tmp_path, model_path):
    held = HeldApp(tmp_path, model_path, max_inflight=1, max_queue=4, queue_timeout_s=0.3)
    with serving(held.app) as url, httpx.Client(base_url=url, headers=AUTH_A, timeout=60) as c:
        sid = c.post("/v1/sessions", json={"camera": CAMERA_JSON}).json()["id"]
        holder = held.hold(url)
        t0 = time.monotonic()
        r = c.send(frame_request(url, sid, 0))
        assert 0.25 < time.monotonic() - t0 < 5.0
        assert_shed(r)
        held.released.set()
        holder.join(timeout=30)
        assert held.dropped("queue_timeout") == 1
        assert c.get(f"/v1/sessions/{sid}/frames").json()["indices"] == []
        assert c.send(frame_request(url, sid, 0)).status_code == 200  # a free slot: runs


def test_retry_after_follows_how_long_the_queue_stays_full(tmp_path, model_path):
    # Before: 1 however long the overload lasted (the estimate was the queue ahead alone,
    # which the queue's bounds keep under a second), so refused clients came back at once.
    held = HeldApp(tmp_path, model_path, max_inflight=1, max_queue=0, queue_timeout_s=60)
    with serving(held.app) as url, httpx.Client(base_url=url, headers=AUTH_A, timeout=60) as c:
        sid = c.post("/v1/sessions", json={"camera": CAMERA_JSON}).json()["id"]
        holder = held.hold(url)
        first = c.send(frame_request(url, sid, 0))
        assert_shed(first)
        assert int(first.headers["Retry-After"]) == 1
        time.sleep(3.2)
        later = c.send(frame_request(url, sid, 0))
        assert_shed(later)
        assert int(later.headers["Retry-After"]) >= 3, later.headers["Retry-After"]
        preview = c.get(f"/v1/sessions/{sid}/map")  # a heavy read is told the same
        assert_shed(preview)
        assert int(preview.headers["Retry-After"]) >= 3
        held.released.set()
        holder.join(timeout=30)
        # Drained after ≈ 3.3 s: an overload soon after starts from that measured time.
        held.released.clear()
        holder = held.hold(url)
        again = c.send(frame_request(url, sid, 0))
        assert_shed(again)
        assert int(again.headers["Retry-After"]) >= 3, again.headers["Retry-After"]
        held.released.set()
        holder.join(timeout=30)
        assert c.send(frame_request(url, sid, 0)).status_code == 200


def test_retry_after_is_bounded_and_forgets_an_old_overload():
    now = [1000.0]

    async def main() -> None:
        gate = Admission(max_inflight=1, max_queue=0, queue_timeout_s=1.0, clock=lambda: now[0])
        release = asyncio.Event()

        async def hold() -> None:
            async with gate.slot():
                await release.wait()

        holder = asyncio.create_task(hold())
        await asyncio.sleep(0)
        assert gate.saturated() and gate.shed_now().retry_after_s == 1
        now[0] += 12.3
        assert gate.shed_now().retry_after_s == 13  # saturated for 12.3 s so far
        now[0] += 100.0
        assert gate.shed_now().retry_after_s == 30  # bounded
        release.set()
        await holder  # drained, 112.3 s after the first refusal
        assert not gate.saturated()
        release.clear()
        holder = asyncio.create_task(hold())
        await asyncio.sleep(0)
        assert gate.shed_now().retry_after_s == 30  # the last overload's drain time, bounded
        release.set()
        await holder
        now[0] += 61.0  # a minute later the last overload no longer counts
        release.clear()
        holder = asyncio.create_task(hold())
        await asyncio.sleep(0)
        assert gate.shed_now().retry_after_s <= 3  # the queue ahead alone
        release.set()
        await holder

    asyncio.run(main())


@pytest.fixture(scope="module")
def tiny_server(tmp_path_factory, model_path):
    proc = ServerProcess(
        tmp_path_factory.mktemp("overload"), model_path, max_inflight=1, max_queue=1
    ).start()
    yield proc
    proc.stop()


def test_flood_is_shed_with_retry_after_and_healthz_stays_fast(tiny_server):
    """Eight clients send frames (model inference) back to back for three seconds at a server
    with one slot and one queue place: some are shed (503 + Retry-After), every 200 is
    committed and nothing else is, and /healthz answers quickly throughout."""
    url = tiny_server.url
    with httpx.Client(base_url=url, headers=AUTH_A) as c:
        sid = c.post("/v1/sessions", json={"camera": CAMERA_JSON}).json()["id"]
    rng = np.random.default_rng(0)
    images = [image_bytes(rng) for _ in range(4)]
    answers: dict[int, httpx.Response] = {}
    lock = threading.Lock()
    stop = time.monotonic() + 3.0
    start = threading.Barrier(9)

    def client(k: int) -> None:
        with httpx.Client(timeout=30) as c:
            start.wait()
            n = 0
            while time.monotonic() < stop:
                index = k * 10_000 + n
                r = c.send(frame_request(url, sid, index, images[n % len(images)]))
                with lock:
                    answers[index] = r
                n += 1

    threads = [threading.Thread(target=client, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    start.wait()
    probes = []
    with httpx.Client(base_url=url, timeout=5) as prober:
        while time.monotonic() < stop:
            t0 = time.monotonic()
            assert prober.get("/healthz").status_code == 200
            probes.append(time.monotonic() - t0)
            time.sleep(0.1)
    for t in threads:
        t.join(timeout=60)
    statuses = {r.status_code for r in answers.values()}
    assert statuses <= {200, 503}, statuses
    shed = [r for r in answers.values() if r.status_code == 503]
    assert shed, "a flood at one slot + one queue place must shed some requests"
    for r in shed:
        assert_shed(r)
    ok = sorted(i for i, r in answers.items() if r.status_code == 200)
    assert ok, "some frames must get through"
    with httpx.Client(base_url=url, headers=AUTH_A) as c:
        assert c.get(f"/v1/sessions/{sid}/frames").json()["indices"] == ok
    # every probe answered; typically in milliseconds (the bound leaves room for a machine
    # shared with other jobs: the deterministic test above checks 0.5 s with every slot held)
    assert len(probes) >= 3 and float(np.median(probes)) < 0.5 and max(probes) < 2.0, probes


def test_a_batch_weighs_as_its_frames_in_the_expected_wait():
    """One slot held by a batch of 32 frames at 50 ms a frame: a newcomer can expect 1.6 s,
    past the 1 s queue timeout, and is shed at once; held by one frame, it waits."""

    async def main() -> None:
        for weight, shed in ((32, True), (1, False)):
            gate = Admission(max_inflight=1, max_queue=8, queue_timeout_s=1.0)
            gate._hold_s = 0.05  # per frame
            release = asyncio.Event()

            async def holder(gate=gate, weight=weight, release=release) -> None:
                async with gate.slot(weight=weight):
                    await release.wait()

            task = asyncio.create_task(holder())
            await asyncio.sleep(0.01)
            assert gate.saturated() is shed
            release.set()
            await task
            # the slot was held ~10 ms for `weight` frames: the estimate moves per frame
            assert gate._hold_s < 0.05 and (gate.inflight, gate.queued) == (0, 0)

    asyncio.run(main())
