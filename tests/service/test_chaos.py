"""Proof under faults: 3 replicas on one PostgreSQL database (made and dropped by the test), 4
sessions streaming fleet-side detections through a client that moves a request to another
replica on a connection error, and a replica killed -9 three times (a seeded choice of
replica, at seeded moments of the stream) and restarted. Expected: no acknowledged frame
lost, no frame committed twice, and each session's labels identical (hash) to one map that
saw the same frames in one process (which is what one replica gives: ``test_replicas.py``)."""

from __future__ import annotations

import hashlib
import json
import threading
import time

import httpx
import numpy as np

from mapping.contracts.detections import Detection
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig
from tests.service.conftest import AUTH_A, CAMERA_JSON, ServerProcess, det_json, synthetic_stream
from tests.service.test_replicas import database_url, labels_key, start_replicas  # noqa: F401

N_SESSIONS, N_FRAMES = 4, 50
KILL_AT = (40, 90, 140)  # total acknowledged frames (of 200) before each kill
REQUEST_DEADLINE_S = 60.0


class FailoverClient:
    """Sends each request to one replica, and on a connection error (or a 503) to the next.

    Frame requests are idempotent (a repeat of a committed frame is replayed), so a request
    whose replica died before it answered is simply sent again elsewhere.
    """

    def __init__(self, urls: list[str], first: int = 0):
        self._clients = [httpx.Client(base_url=u, headers=AUTH_A, timeout=10.0) for u in urls]
        self._next = first
        self.moves = 0

    def close(self) -> None:
        for c in self._clients:
            c.close()

    def request(self, method: str, url: str, **kwargs) -> httpx.Response:
        deadline = time.monotonic() + REQUEST_DEADLINE_S
        while True:
            client = self._clients[self._next % len(self._clients)]
            try:
                response = client.request(method, url, **kwargs)
                if response.status_code != 503:
                    response.raise_for_status()
                    return response
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, f"{method} {url}: no replica answered"
            self._next += 1  # move to another replica
            self.moves += 1
            time.sleep(0.05)


def _labels_hash(per_frame: list[list[dict]]) -> str:
    return hashlib.sha256(repr([labels_key(x) for x in per_frame]).encode()).hexdigest()


def _stream_session(client, session_id, stream, acked, total, errors, s: int) -> None:
    """Sends session ``s``'s frames, spread over the replicas; records each answer."""
    try:
        for k in range(N_FRAMES):
            meta = {"index": k, "timestamp": 0.1 * k,
                    "T_world_cam": stream.poses[k].ravel().tolist(),
                    "detections": [det_json(d) for d in stream.detections[k]]}  # fmt: skip
            client._next = s + k  # spread the frames of a session over the replicas
            answer = client.request(
                "POST", f"/v1/sessions/{session_id}/frames", data={"meta": json.dumps(meta)}
            ).json()
            acked[k] = answer
            total.release()
    except BaseException as exc:
        errors.append(exc)


def _chaos(replicas, model_path, total, kills, errors) -> None:
    """Kills -9 a seeded choice of replica past each of ``KILL_AT`` acknowledged frames, at a
    seeded moment, and restarts it on its port."""
    rng = np.random.default_rng(0)
    try:
        seen = 0
        for threshold in KILL_AT:
            while seen < threshold:
                if not total.acquire(timeout=REQUEST_DEADLINE_S):
                    raise TimeoutError("the stream stalled")
                seen += 1
            time.sleep(float(rng.uniform(0.0, 0.3)))  # a random moment past the threshold
            victim = int(rng.integers(len(replicas)))
            replicas[victim].kill9()
            kills.append(victim)
            replicas[victim] = ServerProcess(
                replicas[victim].data_dir, model_path, port=replicas[victim].port,
                log=replicas[victim].log, **replicas[victim].env,
            )  # fmt: skip
            replicas[victim].start()
    except BaseException as exc:
        errors.append(exc)


def _check_session(reader, sid: str, stream, acked: dict[int, dict], camera) -> None:
    """Every frame acknowledged is stored, once, as acknowledged, and the served labels are
    those of one map that saw the same frames in one process."""
    assert sorted(acked) == list(range(N_FRAMES))  # every frame acknowledged
    session = reader.request("GET", f"/v1/sessions/{sid}").json()
    indices = reader.request("GET", f"/v1/sessions/{sid}/frames").json()["indices"]
    assert indices == list(range(N_FRAMES)) and session["frames"] == N_FRAMES
    assert session["map_revision"] == N_FRAMES  # one revision a frame: none twice
    for k in (0, N_FRAMES // 2, N_FRAMES - 1):  # acknowledged = what is stored
        frame = reader.request("GET", f"/v1/sessions/{sid}/frames/{k}").json()
        assert frame["detections"] == acked[k]["detections"]
    reference = LandmarkMap(camera, MapConfig())
    for k in range(N_FRAMES):
        reference.add_frame(k, stream.poses[k], stream.detections[k])
    expected = [
        [Detection.as_dict(d) for d in reference.labels_for_frame(k)] for k in range(N_FRAMES)
    ]
    served = [
        reader.request("GET", f"/v1/sessions/{sid}/frames/{k}/labels").json()["labels"]
        for k in range(N_FRAMES)
    ]
    assert _labels_hash(served) == _labels_hash(expected), f"session {sid}"


def test_replicas_killed_at_random_lose_no_acknowledged_frame(
    tmp_path,
    model_path,
    camera,
    database_url,  # noqa: F811
):
    started = time.monotonic()
    streams = [synthetic_stream(camera, N_FRAMES, seed=10 + s) for s in range(N_SESSIONS)]
    replicas = start_replicas(3, tmp_path / "data", model_path, database_url, fsync="true")
    urls = [r.url for r in replicas]
    acked: list[dict[int, dict]] = [{} for _ in range(N_SESSIONS)]
    errors: list[BaseException] = []
    total = threading.Semaphore(0)  # one release per acknowledged frame
    kills: list[int] = []
    clients = [FailoverClient(urls, first=s) for s in range(N_SESSIONS)]
    session_ids = [
        c.request("POST", "/v1/sessions", json={"name": f"s{s}", "camera": CAMERA_JSON})
        .json()["id"]
        for s, c in enumerate(clients)
    ]  # fmt: skip
    threads = [
        threading.Thread(target=_stream_session, args=(clients[s], session_ids[s], streams[s],
                                                       acked[s], total, errors, s))
        for s in range(N_SESSIONS)
    ]  # fmt: skip
    threads.append(
        threading.Thread(target=_chaos, args=(replicas, model_path, total, kills, errors))
    )
    try:
        for th in threads:
            th.start()
        for th in threads:
            th.join(timeout=120)
        assert not errors, errors
        assert len(kills) == len(KILL_AT)
        assert sum(c.moves for c in clients) > 0, "no request had to move to another replica"
        for s in range(N_SESSIONS):
            _check_session(clients[0], session_ids[s], streams[s], acked[s], camera)
        assert time.monotonic() - started < 120, "the chaos test must stay under 2 min"
    finally:
        for c in clients:
            c.close()
        for replica in replicas:
            replica.stop()
