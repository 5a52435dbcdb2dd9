"""The embedded store: version-checked commits, blobs, cascade deletes; images and poses."""

from __future__ import annotations

import sqlite3
import threading
import time

import numpy as np
import pytest

import service.store as store_module
from service.errors import InvalidInput
from service.images import decode_image
from service.sessions import parse_pose
from service.store import (
    _SCHEMA,
    SCHEMA_VERSION,
    FrameRecord,
    NotFound,
    Store,
    VersionConflict,
    decode_state,
    encode_state,
)
from tests.service.conftest import HEIGHT, WIDTH, image_bytes

# Version 0: the same sessions/frames tables, the whole map state in one column.
_SCHEMA_V0 = "\n".join(
    line
    for line in _SCHEMA.split("CREATE TABLE IF NOT EXISTS map_frames")[0].splitlines()
    if "map_base" not in line
)


def _frame(session_id: str, index: int) -> FrameRecord:
    return FrameRecord(session_id, index, 0.1 * index, np.eye(4).ravel().tolist(), None, None,
                       [], "precomputed", None, f"h{index}", 0.0)  # fmt: skip


def _delta(m, frames=(), landmarks=(), deleted=()) -> dict:
    return {"header": {"m": m}, "frames": [{"index": i, "v": m} for i in frames],
            "landmarks": [{"id": i, "v": m} for i in landmarks],
            "deleted_landmarks": list(deleted), "full": False}  # fmt: skip


@pytest.mark.parametrize("fsync", [True, False])
def test_commit_checks_the_version(tmp_path, fsync):
    store = Store(tmp_path, fsync=fsync)
    store.create_session("s", "t", "n", "stream", "open", {"P": [1] * 12}, {}, _delta(0))
    assert store.load_map_parts("s") == (0, {"m": 0}, [], [])
    v1 = store.commit_frames("s", 0, [_frame("s", 0)], _delta(1, [0], [7, 8]), 1)
    assert v1 == 1
    assert store.load_map_parts("s") == (
        1,
        {"m": 1},
        [{"index": 0, "v": 1}],
        [{"id": 7, "v": 1}, {"id": 8, "v": 1}],
    )
    with pytest.raises(VersionConflict):  # a writer that read version 0 lost the race
        store.commit_frames("s", 0, [_frame("s", 1)], _delta(99, [1], [9]), 2)
    assert store.frame_indices("s") == [0] and store.load_map_parts("s")[1] == {"m": 1}
    assert store.get_session("s").frame_count == 1 and store.get_session("s").map_revision == 1
    # A delta upserts by key and deletes merged-away landmarks; the rest is untouched.
    v2 = store.commit_frames("s", 1, [_frame("s", 1)], _delta(2, [1], [8], [7]), 2)
    _, header, frames, landmarks = store.load_map_parts("s")
    assert v2 == 2 and header == {"m": 2}
    assert frames == [{"index": 0, "v": 1}, {"index": 1, "v": 2}]
    assert landmarks == [{"id": 8, "v": 2}]
    # A reader at version 1 gets only what was written after it, deletions included.
    assert store.load_map_changes("s", 1) == (2, {"header": {"m": 2},
        "frames": [{"index": 1, "v": 2}], "landmarks": [{"id": 8, "v": 2}],
        "deleted_landmarks": [7], "full": False})  # fmt: skip
    assert store.load_map_changes("s", 2)[1]["frames"] == []
    assert store.load_map_changes("s", 5) is None  # newer than the store: reload
    # a second Store on the same files (another process) sees the same rows
    other = Store(tmp_path)
    assert other.get_frame("s", 0).timestamp == 0.0
    assert other.load_map_parts("s")[3] == [{"id": 8, "v": 2}]
    store.delete_session("s")
    with pytest.raises(NotFound):
        other.get_frame("s", 0)
    with pytest.raises(NotFound):
        other.load_map_parts("s")
    with pytest.raises(NotFound):
        store.commit_frames("s", 2, [], _delta(3), 0)
    with sqlite3.connect(store.db_path) as conn:
        for table in ("map_frames", "map_landmarks"):
            assert conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0] == 0


def test_concurrent_commits_share_one_transaction(tmp_path, monkeypatch):
    """Group commit: requests queued while one is written go in the next transaction, each
    with its own version check; a conflicting one fails alone; all return only once written."""
    store = Store(tmp_path)
    for sid in "abcd":
        store.create_session(sid, "t", "n", "stream", "open", {}, {}, _delta(0))
    entered, release = threading.Event(), threading.Event()
    real_one, real_batch = store_module._commit_one, store._write_batch

    def slow_one(conn, session_id, *rest):
        if session_id == "a":  # the first writer holds its transaction until released
            entered.set()
            assert release.wait(10)
        return real_one(conn, session_id, *rest)

    batches: list[list[str]] = []

    def counting_batch(batch):
        batches.append(sorted(r.args[0] for r in batch))
        real_batch(batch)

    monkeypatch.setattr(store_module, "_commit_one", slow_one)
    monkeypatch.setattr(store, "_write_batch", counting_batch)
    results: dict[str, object] = {}

    def commit(sid: str, expected: int) -> None:
        try:
            results[sid] = store.commit_frames(sid, expected, [_frame(sid, 0)],
                                               _delta(1, [0], [1]), 1)  # fmt: skip
        except Exception as exc:
            results[sid] = exc

    first = threading.Thread(target=commit, args=("a", 0))
    first.start()
    assert entered.wait(10)
    others = [threading.Thread(target=commit, args=(s, 5 if s == "c" else 0)) for s in "bcd"]
    for t in others:
        t.start()
    deadline = time.monotonic() + 10
    while len(store._queue) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert results == {}  # nobody returns before its transaction commits
    release.set()
    for t in [first, *others]:
        t.join(10)
    assert batches == [["a"], ["b", "c", "d"]]
    assert results["a"] == results["b"] == results["d"] == 1
    assert isinstance(results["c"], VersionConflict)
    assert [store.frame_indices(s) for s in "abcd"] == [[0], [0], [], [0]]
    assert store.load_map_parts("c") == (0, {"m": 0}, [], [])
    assert store.load_map_parts("d")[1:] == ({"m": 1}, [{"index": 0, "v": 1}], [{"id": 1, "v": 1}])


def test_a_failed_transaction_fails_every_request_of_its_batch(tmp_path, monkeypatch):
    store = Store(tmp_path)
    store.create_session("s", "t", "n", "stream", "open", {}, {}, _delta(0))

    def broken_write():
        raise sqlite3.OperationalError("disk I/O error")

    monkeypatch.setattr(store, "_write", broken_write)
    with pytest.raises(sqlite3.OperationalError):
        store.commit_frames("s", 0, [_frame("s", 0)], _delta(1, [0]), 1)
    monkeypatch.undo()
    assert store.commit_frames("s", 0, [_frame("s", 0)], _delta(1, [0]), 1) == 1  # not stuck


def test_full_delta_replaces_the_map(tmp_path):
    store = Store(tmp_path)
    store.create_session("s", "t", "n", "stream", "open", {}, {}, _delta(0))
    store.commit_frames("s", 0, [_frame("s", 0)], _delta(1, [0, 1], [1, 2]), 1)
    full = {**_delta(2, [0], [5]), "full": True}
    store.commit_frames("s", 1, [_frame("s", 0)], full, 2, replace_all=True)
    assert store.load_map_parts("s") == (2, {"m": 2}, [{"index": 0, "v": 2}], [{"id": 5, "v": 2}])
    assert store.load_map_changes("s", 1) is None  # rewritten since: a catch-up cannot know
    assert store.load_map_changes("s", 2)[0] == 2


def test_a_version_0_database_is_migrated(tmp_path, kitti_camera):
    from mapping.landmarks import LandmarkMap
    from tests.mapping.test_landmarks import STATIC_CARS, ego_pose, observe

    m = LandmarkMap(kitti_camera)
    for k in range(8):
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), STATIC_CARS))
    legacy = _SCHEMA_V0.replace("map_header BLOB", "map_state BLOB")
    with sqlite3.connect(tmp_path / "selfsup3d.sqlite") as conn:
        conn.executescript(legacy)
        conn.execute(
            "INSERT INTO sessions (id, tenant, name, kind, status, camera, options, created, "
            "updated, version, map_state, map_revision) VALUES "
            "('s', 't', 'n', 'stream', 'open', '{}', '{}', 0, 0, 3, ?, ?)",
            (encode_state(m.to_state()), m.revision),
        )
    store = Store(tmp_path)
    version, header, frames, landmarks = store.load_map_parts("s")
    assert version == 3
    assert LandmarkMap.from_parts(header, frames, landmarks).to_state() == m.to_state()
    with sqlite3.connect(store.db_path) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    Store(tmp_path)  # opening again is a no-op
    assert store.load_map_parts("s")[0] == 3


def test_blobs_are_content_addressed(tmp_path):
    store = Store(tmp_path)
    sha = store.put_blob(b"abc")
    assert store.put_blob(b"abc") == sha and store.get_blob(sha) == b"abc"
    assert not list(store.blob_path(sha).parent.glob(".tmp-*"))


def test_state_round_trip():
    state = {"landmarks": [{"id": 1, "x": [0.5, 1.25]}], "revision": 3}
    assert decode_state(encode_state(state)) == state


def test_decode_image_checks(rng):
    png, jpeg = image_bytes(rng), image_bytes(rng, ".jpg")
    size = (WIDTH, HEIGHT)
    assert decode_image(png, size)[1] == "png" and decode_image(jpeg, size)[1] == "jpg"
    for bad in (
        b"",
        b"GIF89a....",
        png[:-20],
        jpeg[:-2],
        b"\x89PNG\r\n\x1a\n" + b"0" * 50 + b"IEND",
    ):
        with pytest.raises(InvalidInput) as info:
            decode_image(bad, size)
        assert info.value.field == "image"


def test_parse_pose():
    T = parse_pose(np.eye(4)[:3].ravel())
    assert np.array_equal(T, np.eye(4))
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [1, 2, 3]
    assert np.allclose(parse_pose(T.ravel()), T)
    for bad in ([1.0] * 12, [0.0] * 16, [*list(T.ravel()[:15]), 2.0], [np.inf] + [0.0] * 11):
        with pytest.raises(InvalidInput) as info:
            parse_pose(bad)
        assert info.value.field == "T_world_cam"
