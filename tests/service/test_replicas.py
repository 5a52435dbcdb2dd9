"""Replicas: several real servers on one PostgreSQL database and one data directory (the blob
store and the drive logs), as ``docker/compose.yaml`` runs them.

Frames of one session sent alternately to two replicas give exactly the labels of one
in-process map; a model activated through one replica is served by the other within 2 s; a
drive log or a re-run whose replica is killed mid-way is finished by another, each frame
committed once; a replica that shuts down hands its job over at once (not after the lease).
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import psycopg
import pytest

from mapping.contracts.detections import Detection
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig
from service.client import Client, ServiceHTTPError
from tests.service.conftest import (
    CAMERA_JSON,
    ServerProcess,
    det_json,
    image_bytes,
    pose_forward,
    synthetic_stream,
)
from tests.service.databases import postgres_database

# Short leases, so a dead replica's job passes on within seconds.
_REPLICA_ENV = {"job_lease_s": 2, "job_poll_s": 0.2, "fsync": "false"}


def labels_key(labels: list[dict]) -> list[tuple]:
    """Labels in a comparable form (rounded like the kill -9 test's)."""
    return sorted((x["track_id"], *np.round(x["location"], 6), round(x["rotation_y"], 6))
                  for x in labels)  # fmt: skip


@pytest.fixture
def database_url() -> Iterator[str]:
    with postgres_database() as url:
        yield url


def start_replicas(n, data_dir, model_path, database_url, **env) -> list[ServerProcess]:
    replicas = []
    try:
        for k in range(n):
            replicas.append(
                ServerProcess(data_dir, model_path, log=data_dir.parent / f"replica{k}.log",
                              database_url=database_url, **{**_REPLICA_ENV, **env}).start()
            )  # fmt: skip
    except BaseException:
        for replica in replicas:
            replica.stop()
        raise
    return replicas


def test_frames_alternating_between_two_replicas_give_the_in_process_labels(
    tmp_path, model_path, camera, database_url
):
    n = 60
    stream = synthetic_stream(camera, n, seed=3)
    replicas = start_replicas(2, tmp_path / "data", model_path, database_url)
    try:
        clients = [Client(r.url, "key-a") for r in replicas]
        session_id = clients[0].create_session(CAMERA_JSON)["id"]
        reference = LandmarkMap(camera, MapConfig())
        for k in range(n):
            dets = [det_json(d) for d in stream.detections[k]]
            answer = clients[k % 2].add_frame(session_id, k, stream.poses[k], detections=dets)
            reference.add_frame(k, stream.poses[k], stream.detections[k])
            # each answer is the map of every frame so far, whichever replica made it
            assert answer["revision"] == reference.revision == k + 1
            expected = [Detection.as_dict(d) for d in reference.labels_for_frame(k)]
            assert labels_key(answer["labels"]) == labels_key(expected), k
        for k in range(n):  # and so is what either replica serves afterwards
            served = clients[(k + 1) % 2].labels(session_id, k)
            expected = [Detection.as_dict(d) for d in reference.labels_for_frame(k)]
            assert served["revision"] == n
            assert labels_key(served["labels"]) == labels_key(expected), k
        for c in clients:
            c.close()
    finally:
        for replica in replicas:
            replica.stop()


def test_corrections_through_one_replica_are_served_and_checked_by_the_other(
    tmp_path, model_path, camera, database_url
):
    """A correction committed through replica a is in b's labels at once; b refuses a second
    reviewer's change of the same car (409 naming it); an undo through b is a's too."""
    stream = synthetic_stream(camera, 16, seed=3)
    replicas = start_replicas(2, tmp_path / "data", model_path, database_url)
    try:
        a, b = (Client(r.url, "key-a") for r in replicas)
        session_id = a.create_session(CAMERA_JSON)["id"]
        for k in range(16):
            dets = [det_json(d) for d in stream.detections[k]]
            (a, b)[k % 2].add_frame(session_id, k, stream.poses[k], detections=dets)
        seen = b.all_labels(session_id)
        car = seen["frames"][8]["labels"][0]["track_id"]
        made = a.correct(session_id, "set_motion", seen["version"], "ana", landmark=car,
                         motion="parked")  # fmt: skip
        served = b.all_labels(session_id)
        assert served["version"] == made["revision"]
        mine = [x for f in served["frames"] for x in f["labels"] if x["track_id"] == car]
        assert mine and all(x["corrections"] == [made["id"]] for x in mine)
        with pytest.raises(ServiceHTTPError) as conflict:
            b.correct(session_id, "delete", seen["version"], "ben", landmark=car)
        assert conflict.value.status == 409 and made["id"] in str(conflict.value)
        undone = b.undo(session_id, made["id"])
        assert a.corrections(session_id) == {"session_id": session_id,
                                             "revision": undone["revision"],
                                             "corrections": [], "unattached": []}  # fmt: skip
        a.close()
        b.close()
    finally:
        for replica in replicas:
            replica.stop()


def test_a_model_activated_through_one_replica_is_served_by_the_other_within_2s(
    tmp_path, model_dir, database_url
):
    replicas = start_replicas(2, tmp_path / "data", model_dir / "model.onnx", database_url)
    try:
        a, b = (Client(r.url, "key-a") for r in replicas)
        rng = np.random.default_rng(0)
        session_id = b.create_session(CAMERA_JSON)["id"]
        first = b.add_frame(session_id, 0, pose_forward(0.0), image=image_bytes(rng))
        builtin = first["model_version"]  # b has the builtin model loaded and cached
        uploaded = a.upload_model(model_dir / "model_v2.onnx", name="v2")["version"]
        assert uploaded != builtin
        a.activate_model(uploaded)
        activated = time.monotonic()
        k, seen = 1, builtin
        while seen != uploaded:
            assert time.monotonic() - activated < 2.0, "replica b still serves the old model"
            seen = b.add_frame(session_id, k, pose_forward(0.5 * k), image=image_bytes(rng))[
                "model_version"
            ]
            k += 1
        # every frame records the model that made its detections, on either replica
        frame = a._request("GET", f"/v1/sessions/{session_id}/frames/{k - 1}").json()
        assert frame["model_version"] == uploaded
        assert b.models()["active"] == uploaded
        a.close()
        b.close()
    finally:
        for replica in replicas:
            replica.stop()


def _upload_and_wait(replica: ServerProcess, log, frames: int) -> str:
    """Uploads a drive log through ``replica``; returns its session once ``frames`` are in."""
    with Client(replica.url, "key-a") as c:
        session_id = c.upload_drive_log(log)["id"]
        deadline = time.monotonic() + 120
        while c.session(session_id)["frames"] < frames:
            assert time.monotonic() < deadline
            time.sleep(0.02)
    return session_id


def _job_owner(database_url: str, session_id: str) -> str | None:
    with psycopg.connect(database_url) as conn:
        row = conn.execute("SELECT owner FROM jobs WHERE session_id = %s", (session_id,)).fetchone()
    return row[0] if row else None


def test_a_drive_log_whose_replica_dies_is_finished_by_another(
    tmp_path, model_path, camera, database_url
):
    from tests.service.test_drive_logs import make_log

    n = 300  # so that the job is still running when its replica dies, on a fast machine too
    log = make_log(tmp_path / "drive", camera, n, seed=2)
    replicas = start_replicas(2, tmp_path / "data", model_path, database_url)
    try:
        session_id = _upload_and_wait(replicas[0], log, frames=5)
        owner = _job_owner(database_url, session_id)
        assert owner is not None
        pids = [r.proc.pid for r in replicas]
        dying = pids.index(int(owner.split(":")[1]))  # exactly one replica holds the job
        replicas[dying].kill9()
        survivor = replicas[1 - dying]
        with Client(survivor.url, "key-a") as c:
            during = c.session(session_id)  # progress shows from the other replica
            assert during["status"] == "processing" and during["frames"] >= 5
            done = c.wait(session_id, timeout=120, poll=0.1)
            assert done["status"] == "closed" and done["frames"] == n, done
            # one map revision per frame: no frame was committed twice
            assert done["map_revision"] == n
            indices = c._request("GET", f"/v1/sessions/{session_id}/frames").json()["indices"]
            assert indices == list(range(n))
        assert _job_owner(database_url, session_id) is None
        with psycopg.connect(database_url) as conn:
            assert conn.execute("SELECT count(*) FROM jobs").fetchone()[0] == 0
    finally:
        for replica in replicas:
            replica.stop()


def _queued(database_url: str, session_id: str) -> bool:
    with psycopg.connect(database_url) as conn:
        query = "SELECT 1 FROM jobs WHERE session_id = %s"
        return conn.execute(query, (session_id,)).fetchone() is not None


def _wait_owner(database_url: str, session_id: str, timeout: float = 60.0) -> str:
    deadline = time.monotonic() + timeout
    while (owner := _job_owner(database_url, session_id)) is None:
        assert time.monotonic() < deadline, "no replica claimed the job"
        time.sleep(0.01)
    return owner


def _replica_of(replicas: list[ServerProcess], owner: str) -> int:
    return [r.proc.pid for r in replicas].index(int(owner.split(":")[1]))


def test_a_replica_that_shuts_down_hands_its_job_over_at_once(
    tmp_path, model_path, camera, database_url
):
    from tests.service.test_drive_logs import make_log

    # Enough frames that the job cannot finish between the 5th and the shutdown, however
    # fast the machine (60 did, on a fast one).
    n, lease_s = 600, 120
    log = make_log(tmp_path / "drive", camera, n, seed=4)
    replicas = start_replicas(2, tmp_path / "data", model_path, database_url, job_lease_s=lease_s)
    try:
        session_id = _upload_and_wait(replicas[0], log, frames=5)
        owner = _replica_of(replicas, _wait_owner(database_url, session_id))
        stopped = time.monotonic()
        replicas[owner].stop()  # SIGTERM: the job goes back to the queue
        assert _queued(database_url, session_id)  # unfinished
        with Client(replicas[1 - owner].url, "key-a") as c:
            done = c.wait(session_id, timeout=lease_s / 2, poll=0.1)  # not the lease's expiry
            assert done["status"] == "closed" and done["frames"] == n == done["map_revision"]
        assert time.monotonic() - stopped < lease_s / 2
    finally:
        for replica in replicas:
            replica.stop()


def test_a_rerun_whose_replica_dies_is_finished_by_another(tmp_path, model_dir, database_url):
    n = 80
    replicas = start_replicas(2, tmp_path / "data", model_dir / "model.onnx", database_url)
    try:
        a, b = (Client(r.url, "key-a") for r in replicas)
        rng = np.random.default_rng(5)
        session_id = a.create_session(CAMERA_JSON)["id"]
        for k in range(n):
            a.add_frame(session_id, k, pose_forward(0.5 * k), image=image_bytes(rng))
        a.close_session(session_id)
        version = a.upload_model(model_dir / "model_v2.onnx", name="v2")["version"]
        assert a.rerun(session_id, version)["status"] == "processing"
        dying = _replica_of(replicas, _wait_owner(database_url, session_id))
        replicas[dying].kill9()
        assert _queued(database_url, session_id)  # killed in the middle of the re-run
        survivor = (a, b)[1 - dying]
        done = survivor.wait(session_id, timeout=120, poll=0.1)
        assert done["status"] == "closed" and done["frames"] == n, done
        for k in (0, n // 2, n - 1):  # every frame detected again by the re-run's model
            frame = survivor._request("GET", f"/v1/sessions/{session_id}/frames/{k}").json()
            assert frame["model_version"] == version
        indices = survivor._request("GET", f"/v1/sessions/{session_id}/frames").json()["indices"]
        assert indices == list(range(n))
        a.close()
        b.close()
    finally:
        for replica in replicas:
            replica.stop()
