"""One queue, every tenant served: claims go round the tenants, a drive log yields its worker
after a slice of frames, a re-run that cannot yield has a wall budget, and a job's frames
take admission slots as requests do.

Before, a replica claimed the oldest job and ran it to the end: one tenant's long drive log
(or its ten short ones) held every other tenant's job behind it, and a job's frames decoded
and ran the network beside the requests the admission gate had already let in.
"""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest

from mapping.map.delta import MapDelta
from service.store import Store
from tests.service.conftest import (
    AUTH_A,
    AUTH_B,
    CAMERA_JSON,
    ServerProcess,
    drive_log_tar,
    image_bytes,
    pose_forward,
)
from tests.service.databases import ENGINES, database
from tests.service.inprocess import serving
from tests.service.test_overload import HeldApp, wait_until

_EMPTY_MAP = MapDelta(0, 0)


def _queued(store: Store, session_id: str, tenant: str) -> None:
    store.create_session(session_id, tenant, "n", "drive_log", "processing", {}, {},
                         _EMPTY_MAP, job={"type": "drive_log"})  # fmt: skip


# --- the claim order, on both engines --------------------------------------------------------


def test_a_worker_goes_round_the_tenants(tmp_path, database_url):
    store = Store(tmp_path, database_url=database_url, fsync=False)
    for sid in ("a1", "a2", "a3"):  # tenant a queues three drive logs, then tenant b one
        _queued(store, sid, "a")
    _queued(store, "b1", "b")
    served = []
    for _ in range(6):  # one worker: a slice of each claimed job, then it yields
        session_id, attempts = store.claim_job("w", 30.0)
        served.append(session_id)
        assert attempts == 1  # a yield is not an interruption
        store.yield_job(session_id, "w")
    assert served == ["a1", "b1"] * 3  # before: a1 every time
    # a job that finishes passes the turn too: a1 ends, b1 runs before a's next job
    assert store.claim_job("w", 30.0)[0] == "a1"
    store.finish_job("a1", "w", status="closed")
    assert store.claim_job("w", 30.0)[0] == "b1"  # before: a2
    store.finish_job("b1", "w", status="closed")
    assert [store.claim_job("w", 30.0)[0] for _ in range(2)] == ["a2", "a3"]


def test_a_tenant_with_a_running_job_waits_behind_one_with_none(tmp_path, database_url):
    store = Store(tmp_path, database_url=database_url, fsync=False)
    for sid in ("a1", "a2"):
        _queued(store, sid, "a")
    _queued(store, "b1", "b")
    _queued(store, "c1", "c")
    claims = [store.claim_job(f"w{k}", 30.0)[0] for k in range(3)]
    assert claims == ["a1", "b1", "c1"]  # before: a1, a2, b1
    assert store.claim_job("w3", 30.0)[0] == "a2"
    assert store.claim_job("w4", 30.0) is None


def test_a_yield_keeps_a_tenants_own_order_and_only_its_owner_yields(tmp_path, database_url):
    store = Store(tmp_path, database_url=database_url, fsync=False)
    for sid in ("a1", "a2"):
        _queued(store, sid, "a")
    assert store.claim_job("w", 30.0)[0] == "a1"
    store.yield_job("a1", "other")  # not its owner: nothing happens
    assert store.claim_job("w2", 30.0)[0] == "a2"
    store.yield_job("a1", "w")
    store.yield_job("a2", "w2")
    assert store.other_tenant_waiting("a1") is False  # only tenant a's jobs are queued
    _queued(store, "b1", "b")
    assert store.other_tenant_waiting("a1") is True
    assert [store.claim_job("w", 30.0)[0] for _ in range(3)] == ["b1", "a1", "a2"]


# --- over HTTP ---------------------------------------------------------------------------------


def _log_tar(n: int, seed: int) -> bytes:
    """A drive log of ``n`` frames of the test camera (KITTI odometry layout)."""
    rng = np.random.default_rng(seed)
    K = CAMERA_JSON["K"]
    P = [*K[:3], 0.0, *K[3:6], 0.0, *K[6:], 0.0]
    members = {
        "calib.txt": ("P2: " + " ".join(map(str, P)) + "\n").encode(),
        "poses.txt": "".join(
            " ".join(map(str, pose_forward(0.5 * i)[:3].ravel())) + "\n" for i in range(n)
        ).encode(),
        "times.txt": "".join(f"{0.1 * i:.6f}\n" for i in range(n)).encode(),
    }
    images = [image_bytes(rng) for _ in range(4)]
    for i in range(n):
        members[f"image_2/{i:06d}.png"] = images[i % 4]
    return drive_log_tar(members, "log")


def _session(client: httpx.Client, session_id: str) -> dict:
    return client.get(f"/v1/sessions/{session_id}").json()


@pytest.mark.parametrize("engine", ENGINES)
def test_a_long_drive_log_does_not_hold_another_tenants_behind_it(tmp_path, model_path, engine):
    long_log, short_log = _log_tar(160, seed=0), _log_tar(10, seed=1)
    with database(engine) as url:
        env = {"job_slice_frames": 5, **({"database_url": url} if url else {})}
        server = ServerProcess(tmp_path / "store", model_path, **env).start()
        try:
            with (
                httpx.Client(base_url=server.url, headers=AUTH_A, timeout=60) as a,
                httpx.Client(base_url=server.url, headers=AUTH_B, timeout=60) as b,
            ):
                r = a.post("/v1/logs", params={"name": "long"}, content=long_log)
                assert r.status_code == 202, r.text
                long_id = r.json()["id"]
                wait_until(lambda: _session(a, long_id)["frames"] >= 1, timeout=60)
                r = b.post("/v1/logs", params={"name": "short"}, content=short_log)
                assert r.status_code == 202, r.text
                short_id = r.json()["id"]
                wait_until(lambda: _session(b, short_id)["status"] != "processing", timeout=120)
                long_now, short = _session(a, long_id), _session(b, short_id)
                assert short["status"] == "closed" and short["frames"] == 10, short
                # before: the short log waited for all 160 frames of the long one
                assert long_now["status"] == "processing" and long_now["frames"] < 100, long_now
                wait_until(lambda: _session(a, long_id)["status"] != "processing", timeout=300)
                done = _session(a, long_id)
                assert done["status"] == "closed" and done["frames"] == 160, done
                assert done["error"] is None
        finally:
            server.stop()


def test_a_rerun_past_its_budget_fails_with_a_clear_error(tmp_path, model_path):
    server = ServerProcess(tmp_path / "store", model_path, job_budget_s=0.05).start()
    try:
        with httpx.Client(base_url=server.url, headers=AUTH_A, timeout=60) as c:
            sid = c.post("/v1/sessions", json={"camera": CAMERA_JSON}).json()["id"]
            rng = np.random.default_rng(0)
            for k in range(20):
                meta = {"index": k, "T_world_cam": pose_forward(0.5 * k).ravel().tolist()}
                files = {"image": ("i.png", image_bytes(rng), "image/png")}
                r = c.post(
                    f"/v1/sessions/{sid}/frames", data={"meta": json.dumps(meta)}, files=files
                )
                assert r.status_code == 200, r.text
            assert c.post(f"/v1/sessions/{sid}/rerun", json={}).status_code == 202
            wait_until(lambda: _session(c, sid)["status"] != "processing", timeout=60)
            session = _session(c, sid)
            assert session["status"] == "failed", session  # before: open, the re-run done
            assert "budget" in session["error"] and "SELFSUP3D_JOB_BUDGET_S" in session["error"]
            assert session["frames"] == 20  # the frames are kept; only the re-run failed
    finally:
        server.stop()


def test_a_jobs_frames_wait_for_an_admission_slot_as_requests_do(tmp_path, model_path):
    held = HeldApp(tmp_path, model_path, max_inflight=1, max_queue=4, queue_timeout_s=60)
    with serving(held.app) as url, httpx.Client(base_url=url, headers=AUTH_A, timeout=60) as c:
        holder = held.hold(url)  # every slot taken
        r = c.post("/v1/logs", params={"name": "gated"}, content=_log_tar(6, seed=2))
        assert r.status_code == 202, r.text
        sid = r.json()["id"]
        wait_until(lambda: held.admission.queued == 1)  # the job's first frame waits in line
        time.sleep(0.5)
        assert _session(c, sid)["frames"] == 0  # before: the job ran beside the held slot
        held.released.set()
        holder.join(timeout=30)
        wait_until(lambda: _session(c, sid)["status"] != "processing", timeout=60)
        assert _session(c, sid)["status"] == "closed"
        assert held.admission.inflight == 0 and held.admission.queued == 0
