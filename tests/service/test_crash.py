"""kill -9 during a streaming upload: every acknowledged frame and the same labels survive, on
both store engines (SQLite under the data directory, PostgreSQL); so does a drive-log job."""

from __future__ import annotations

import threading
import time

import httpx
import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.camera import Camera
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig
from service.client import Client
from tests.service.conftest import CAMERA_JSON, ServerProcess, det_json, synthetic_stream

N_FRAMES, KILL_AFTER = 300, 140


def _labels_key(labels: list[dict]) -> list[tuple]:
    return sorted((x["track_id"], *np.round(x["location"], 6), round(x["rotation_y"], 6))
                  for x in labels)  # fmt: skip


def test_kill9_during_streaming_loses_nothing_acknowledged(
    tmp_path, model_path, camera: Camera, database_url
):
    stream = synthetic_stream(camera, N_FRAMES, seed=1)
    payloads = [[det_json(d) for d in dets] for dets in stream.detections]
    engine = {"database_url": database_url} if database_url else {}
    server = ServerProcess(tmp_path / "store", model_path, **engine).start()
    with Client(server.url, "key-a") as c:
        session_id = c.create_session(CAMERA_JSON)["id"]
    acked: dict[int, dict] = {}
    enough = threading.Event()

    def upload() -> None:
        with Client(server.url, "key-a", retries=0, timeout=10) as c:
            for k in range(N_FRAMES):
                try:
                    acked[k] = c.add_frame(session_id, k, stream.poses[k], detections=payloads[k])
                except httpx.HTTPError:
                    return  # the server died under us
                if len(acked) >= KILL_AFTER:
                    enough.set()

    thread = threading.Thread(target=upload)
    thread.start()
    assert enough.wait(timeout=240), "the upload did not get far enough"
    server.kill9()
    thread.join(timeout=30)
    assert KILL_AFTER <= len(acked) < N_FRAMES

    server = ServerProcess(tmp_path / "store", model_path, port=server.port, **engine).start()
    try:
        with Client(server.url, "key-a") as c:
            session = c.session(session_id)
            committed = c._request("GET", f"/v1/sessions/{session_id}/frames").json()["indices"]
            # every acknowledged frame is there; at most the one in flight was added besides
            assert set(acked) <= set(committed) and len(committed) - len(acked) in (0, 1)
            assert committed == list(range(len(committed)))
            assert session["map_revision"] == len(committed)
            for k in (0, len(acked) // 2, max(acked)):
                frame = c._request("GET", f"/v1/sessions/{session_id}/frames/{k}").json()
                assert frame["detections"] == acked[k]["detections"]

            # the labels are those of the map that saw exactly the committed frames
            reference = LandmarkMap(camera, MapConfig())
            for k in committed:
                reference.add_frame(k, stream.poses[k], stream.detections[k])
            for k in range(0, len(committed), 7):
                served = c.labels(session_id, k)
                assert served["revision"] == reference.revision
                expected = [Detection.as_dict(d) for d in reference.labels_for_frame(k)]
                assert _labels_key(served["labels"]) == _labels_key(expected), k
            if len(committed) == len(acked):  # the last acknowledged answer is still current
                last = max(acked)
                assert _labels_key(c.labels(session_id, last)["labels"]) == _labels_key(
                    acked[last]["labels"]
                )

            # resume: re-sending the frame in flight is idempotent, then finish the stream
            for k in range(len(acked), N_FRAMES):
                r = c.add_frame(session_id, k, stream.poses[k], detections=payloads[k])
                assert r["replayed"] == (k < len(committed))
            assert c.session(session_id)["map_revision"] == N_FRAMES
        # on PostgreSQL no SQLite file was made: the rows above came from the database
        assert (tmp_path / "store" / "selfsup3d.sqlite").exists() == (database_url is None)
    finally:
        server.stop()


def test_drive_log_job_resumes_after_kill9(tmp_path, model_path, camera, database_url):
    from tests.service.test_drive_logs import make_log

    n = 300  # so that the job is still running when the process dies, on a fast machine too
    log = make_log(tmp_path / "drive", camera, n, seed=2)
    engine = {"database_url": database_url} if database_url else {}
    # A long lease: the restarted process takes the job over at once because the killed
    # process (same host, pid gone) cannot be holding it, not because the lease expired.
    engine["job_lease_s"] = 600
    server = ServerProcess(tmp_path / "store", model_path, **engine).start()
    with Client(server.url, "key-a") as c:
        session_id = c.upload_drive_log(log)["id"]
        deadline = time.monotonic() + 120
        while c.session(session_id)["frames"] < 5:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert c.session(session_id)["status"] == "processing"
    server.kill9()
    server = ServerProcess(tmp_path / "store", model_path, port=server.port, **engine).start()
    try:
        with Client(server.url, "key-a") as c:
            done = c.wait(session_id, timeout=180, poll=0.1)  # far less than the lease
            assert done["status"] == "closed" and done["frames"] == n, done
            assert done["map_revision"] == n
            indices = c._request("GET", f"/v1/sessions/{session_id}/frames").json()["indices"]
            assert indices == list(range(n))
    finally:
        server.stop()
