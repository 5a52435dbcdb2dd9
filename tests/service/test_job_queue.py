"""The store's job queue on both engines: one claim per job, leases that expire, only the
owner finishes, concurrent claimers each get a different job."""

from __future__ import annotations

import threading
import time

import pytest

from mapping.map.delta import MapDelta
from service.store import LeaseLost, NotFound, Store


def _session(store: Store, session_id: str, job: dict | None = None) -> None:
    status = "processing" if job else "open"
    store.create_session(session_id, "t", "n", "stream", status, {}, {}, MapDelta(0, 0),
                         job=job)  # fmt: skip


def test_a_job_is_claimed_once_and_finished_by_its_owner(tmp_path, database_url):
    store = Store(tmp_path, database_url=database_url, fsync=False)
    _session(store, "a", {"type": "drive_log"})
    _session(store, "b")
    assert store.pending_jobs() == 1
    assert store.claim_job("r1", 30.0) == ("a", 1)
    assert store.claim_job("r2", 30.0) is None  # leased to r1
    assert store.renew_jobs("r1", ["a"], 30.0) == set()
    assert store.renew_jobs("r2", ["a"], 30.0) == {"a"}  # r2 never held it
    with pytest.raises(LeaseLost):
        store.finish_job("a", "r2", status="closed")
    store.finish_job("a", "r1", status="closed")
    record = store.get_session("a")
    assert (record.status, record.job, store.pending_jobs()) == ("closed", None, 0)
    with pytest.raises(NotFound):
        store.finish_job("nope", "r1")


def test_an_expired_lease_passes_the_job_to_another_replica(tmp_path, database_url):
    store = Store(tmp_path, database_url=database_url, fsync=False)
    _session(store, "a", {"type": "drive_log"})
    assert store.claim_job("dead", 0.2) == ("a", 1)
    time.sleep(0.3)  # no renewal: the replica died
    assert store.claim_job("r2", 30.0) == ("a", 2)
    assert store.renew_jobs("dead", ["a"], 30.0) == {"a"}  # the old owner learns it lost it
    with pytest.raises(LeaseLost):
        store.finish_job("a", "dead", status="closed")
    store.release_job("a", "r2")  # r2 shuts down: queued again, claimable at once
    assert store.claim_job("r3", 30.0) == ("a", 3)


def test_queue_job_refuses_a_session_being_processed(tmp_path, database_url):
    store = Store(tmp_path, database_url=database_url, fsync=False)
    _session(store, "a")
    assert store.queue_job("a", {"type": "rerun"})
    assert not store.queue_job("a", {"type": "rerun"})
    assert store.get_session("a").status == "processing"
    store.update_session("a", status="open", job=None)  # job=None leaves the queue too
    assert store.pending_jobs() == 0
    store.queue_job("a", {"type": "rerun"})
    store.delete_session("a")
    assert store.pending_jobs() == 0


def test_concurrent_claimers_each_get_a_different_job(tmp_path, database_url):
    store = Store(tmp_path, database_url=database_url, fsync=False)
    for k in range(12):
        _session(store, f"s{k:02d}", {"type": "drive_log"})
    claims: list[str] = []
    guard = threading.Lock()

    def claimer(owner: str) -> None:
        while (claimed := store.claim_job(owner, 30.0)) is not None:
            with guard:
                claims.append(claimed[0])

    threads = [threading.Thread(target=claimer, args=(f"r{k}",)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    assert sorted(claims) == [f"s{k:02d}" for k in range(12)]


def test_a_lease_of_a_gone_process_of_this_host_is_recognised():
    import os
    import socket
    import subprocess
    import sys

    from service.jobs import _dead_local_owner

    host, me = socket.gethostname(), f"{socket.gethostname()}:{os.getpid()}:aaaa"
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    assert _dead_local_owner(f"{host}:{gone}:bbbb", me)  # its pid no longer runs
    assert _dead_local_owner(f"{host}:{os.getpid()}:bbbb", me)  # this pid, an earlier run
    assert not _dead_local_owner(me, me)
    assert not _dead_local_owner(f"{host}:{os.getppid()}:bbbb", me)  # alive
    assert not _dead_local_owner(f"elsewhere:{gone}:bbbb", me)  # another host: its lease
    assert not _dead_local_owner("garbage", me)


def test_jobs_of_a_store_made_before_the_queue_are_queued_by_the_upgrade(tmp_path, database_url):
    from alembic import command

    from service.store.migrate import _config

    store = Store(tmp_path, database_url=database_url, fsync=False)
    _session(store, "a", {"type": "drive_log"})
    _session(store, "b")
    with store.engine.begin() as conn:
        command.downgrade(_config(conn), "0003")  # the layout before 0004: sessions.job only
    upgraded = Store(tmp_path, database_url=database_url, fsync=False)
    assert upgraded.pending_jobs() == 1
    assert upgraded.claim_job("r1", 30.0) == ("a", 1)
