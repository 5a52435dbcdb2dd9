"""The store on both engines (SQLite, PostgreSQL): version-checked commits, blobs, cascade
deletes, migrations of stores made by earlier code; images and poses."""

from __future__ import annotations

import base64
import dataclasses
import json
import shutil
import sqlite3
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pydantic import SecretStr
from sqlalchemy import func, inspect, select, text
from sqlalchemy.engine import make_url

import service.store.frame_commits as commits_module
from mapping.map.delta import FramePart, LandmarkPart, MapDelta, decode_part, encode_part
from mapping.map.observations import N_COLUMNS
from service.errors import InvalidInput
from service.frame_step import parse_pose
from service.images import decode_image
from service.store import (
    HEAD,
    SCHEMA_VERSION,
    BlobMissing,
    FrameRecord,
    NotFound,
    SchemaTooNew,
    Store,
    VersionConflict,
    decode_state,
    encode_state,
)
from service.store.engine import database_url as resolve_url
from service.store.tables import map_frames, map_landmarks
from tests.service.conftest import HEIGHT, WIDTH, image_bytes
from tests.service.databases import database

DATA = Path(__file__).parent / "data"
# Version 0 (before the map was stored in parts), as the code of that time created it: the
# sessions and frames tables, the whole map state in sessions.map_state.
_SCHEMA_V0 = """
CREATE TABLE sessions (
    id TEXT PRIMARY KEY, tenant TEXT NOT NULL, name TEXT NOT NULL, kind TEXT NOT NULL,
    status TEXT NOT NULL, camera TEXT NOT NULL, options TEXT NOT NULL, created REAL NOT NULL,
    updated REAL NOT NULL, version INTEGER NOT NULL DEFAULT 0, map_state BLOB,
    map_revision INTEGER NOT NULL DEFAULT 0, frames_expected INTEGER, job TEXT, error TEXT
);
CREATE INDEX sessions_tenant ON sessions (tenant, created);
CREATE TABLE frames (
    session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    idx INTEGER NOT NULL, timestamp REAL NOT NULL, pose TEXT NOT NULL, image_sha TEXT,
    image_ext TEXT, detections TEXT NOT NULL, source TEXT NOT NULL, model_version TEXT,
    request_hash TEXT NOT NULL, created REAL NOT NULL, PRIMARY KEY (session_id, idx)
);
"""


def _frame(session_id: str, index: int) -> FrameRecord:
    return FrameRecord(session_id, index, 0.1 * index, np.eye(4).ravel().tolist(), None, None,
                       [], "precomputed", None, f"h{index}", 0.0)  # fmt: skip


_EYE = np.eye(4).ravel().tolist()  # _frame's pose, as its frame row holds it


def _header(m: int) -> bytes:
    return encode_part({"m": m})  # the store keeps a header's bytes as they are


def _f(index: int, m: int) -> FramePart:
    """A map frame part of _delta (opaque bytes to the store)."""
    return FramePart(index, f"frame {index} of {m}".encode())


def _lm(lid: int, m: int) -> LandmarkPart:
    """A landmark part of _delta without observation rows (its fused fields say so)."""
    fused = encode_part({"id": lid, "v": m, "obs_columns": N_COLUMNS, "obs_rows": 0})
    return LandmarkPart(lid, fused, np.zeros((0, N_COLUMNS)))


def _delta(m, frames=(), landmarks=(), deleted=(), header: bool = False) -> MapDelta:
    """A delta of map revision ``m`` (next landmark id ``10 m``); ``header``: with one."""
    return MapDelta(m, 10 * m, _header(m) if header else None,
                    tuple(_f(i, m) for i in frames), tuple(_lm(i, m) for i in landmarks),
                    tuple(deleted))  # fmt: skip


_NEW = _delta(0, header=True)  # a new session's map


def _parts(m: int, frames=(), landmarks=(), header: int = 0) -> MapDelta:
    """What ``load_map_parts`` gives back: the latest counters (revision ``m``), the header of
    revision ``header``, the frame and landmark parts as written."""
    return MapDelta(m, 10 * m, _header(header), tuple(frames), tuple(landmarks), full=True)


@pytest.mark.parametrize("fsync", [True, False])
def test_commit_checks_the_version(tmp_path, fsync, database_url):
    store = Store(tmp_path, fsync=fsync, database_url=database_url)
    store.create_session("s", "t", "n", "stream", "open", {"P": [1] * 12}, {}, _NEW)
    assert store.load_map_parts("s") == (0, _parts(0), {})
    v1 = store.commit_frames("s", 0, [_frame("s", 0)], _delta(1, [0], [7, 8]))
    assert v1 == 1
    assert store.load_map_parts("s") == (
        1,
        _parts(1, [_f(0, 1)], [_lm(7, 1), _lm(8, 1)]),
        {0: _EYE},
    )
    with pytest.raises(VersionConflict):  # a writer that read version 0 lost the race
        store.commit_frames("s", 0, [_frame("s", 1)], _delta(99, [1], [9], header=True))
    assert store.frame_indices("s") == [0] and store.load_map_parts("s")[1] == _parts(
        1, [_f(0, 1)], [_lm(7, 1), _lm(8, 1)]
    )
    assert store.get_session("s").frame_count == 1 and store.get_session("s").map_revision == 1
    # A delta upserts by key and deletes merged-away landmarks; the rest is untouched.
    v2 = store.commit_frames("s", 1, [_frame("s", 1)], _delta(2, [1], [8], [7]))
    _, parts, poses = store.load_map_parts("s")
    assert v2 == 2 and parts == _parts(2, [_f(0, 1), _f(1, 2)], [_lm(8, 2)])
    assert poses == {0: _EYE, 1: _EYE}
    # A reader at version 1 gets only what was written after it, deletions included, and
    # no header (none was written since).
    assert store.load_map_changes("s", 1) == (
        2,
        MapDelta(2, 20, None, (_f(1, 2),), (_lm(8, 2),), (7,)),
        {1: _EYE},
    )
    assert store.load_map_changes("s", 2)[1] == MapDelta(2, 20)
    assert store.load_map_changes("s", 5) is None  # newer than the store: reload
    # A delta with a header (another config) replaces it; a reader from before gets it.
    v3 = store.commit_frames("s", 2, [], _delta(3, header=True))
    assert store.load_map_parts("s")[1].header == _header(3)
    assert store.load_map_changes("s", 2) == (v3, MapDelta(3, 30, _header(3)), {})
    assert store.load_map_changes("s", 3)[1].header is None
    # a second Store on the same files (another process) sees the same rows
    other = Store(tmp_path, database_url=database_url)
    assert other.get_frame("s", 0).timestamp == 0.0
    assert other.load_map_parts("s")[1].landmarks == (_lm(8, 2),)
    store.delete_session("s")
    with pytest.raises(NotFound):
        other.get_frame("s", 0)
    with pytest.raises(NotFound):
        other.load_map_parts("s")
    with pytest.raises(NotFound):
        store.commit_frames("s", 3, [], _delta(4))
    with store.engine.connect() as conn:
        for table in (map_frames, map_landmarks):
            assert conn.execute(select(func.count()).select_from(table)).scalar() == 0


def test_the_store_keeps_a_landmarks_rows_in_runs(tmp_path, database_url):
    """A part that continues the stored rows appends a run; one with all its rows replaces
    them; a load gives all of them back, a reader catching up the ones written since."""
    store = Store(tmp_path, database_url=database_url, fsync=False)
    store.create_session("s", "t", "n", "stream", "open", {}, {}, _NEW)
    rows = np.arange(5 * N_COLUMNS, dtype=np.float64).reshape(5, N_COLUMNS)

    def part(obs_from: int, upto: int) -> LandmarkPart:
        fused = encode_part({"id": 3, "obs_columns": N_COLUMNS, "obs_rows": upto})
        return LandmarkPart(3, fused, rows[obs_from:upto], obs_from)

    version = 0
    for obs_from, upto in ((0, 2), (2, 3), (3, 5)):
        delta = MapDelta(version + 1, 4, landmarks=(part(obs_from, upto),))
        version = store.commit_frames("s", version, [], delta)
    assert store.load_map_parts("s")[1].landmarks == (part(0, 5),)
    assert store.load_map_changes("s", 1)[1].landmarks == (part(2, 5),)
    version = store.commit_frames("s", version, [], MapDelta(4, 4, landmarks=(part(0, 4),)))
    assert store.load_map_parts("s")[1].landmarks == (part(0, 4),)
    assert store.load_map_changes("s", 2)[1].landmarks == (part(0, 4),)  # rewritten since


def test_concurrent_commits_share_one_transaction(tmp_path, monkeypatch, database_url):
    """Group commit: requests queued while one is written go in the next transaction, each
    with its own version check; a conflicting one fails alone; all return only once written."""
    store = Store(tmp_path, database_url=database_url)
    for sid in "abcd":
        store.create_session(sid, "t", "n", "stream", "open", {}, {}, _NEW)
    entered, release = threading.Event(), threading.Event()
    real_one, real_batch = commits_module._commit_one, store._write_batch

    def slow_one(conn, session_id, *rest):
        if session_id == "a":  # the first writer holds its transaction until released
            entered.set()
            assert release.wait(10)
        return real_one(conn, session_id, *rest)

    batches: list[list[str]] = []

    def counting_batch(batch):
        batches.append(sorted(r.args[0] for r in batch))
        real_batch(batch)

    monkeypatch.setattr(commits_module, "_commit_one", slow_one)
    monkeypatch.setattr(store, "_write_batch", counting_batch)
    results: dict[str, object] = {}

    def commit(sid: str, expected: int) -> None:
        try:
            results[sid] = store.commit_frames(sid, expected, [_frame(sid, 0)],
                                               _delta(1, [0], [1]))  # fmt: skip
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
    assert store.load_map_parts("c") == (0, _parts(0), {})
    assert store.load_map_parts("d")[1:] == (_parts(1, [_f(0, 1)], [_lm(1, 1)]), {0: _EYE})


def test_a_failed_transaction_fails_every_request_of_its_batch(tmp_path, monkeypatch, database_url):
    store = Store(tmp_path, database_url=database_url)
    store.create_session("s", "t", "n", "stream", "open", {}, {}, _NEW)

    def broken_write():
        raise sqlite3.OperationalError("disk I/O error")

    monkeypatch.setattr(store, "_write", broken_write)
    with pytest.raises(sqlite3.OperationalError):
        store.commit_frames("s", 0, [_frame("s", 0)], _delta(1, [0]))
    monkeypatch.undo()
    assert store.commit_frames("s", 0, [_frame("s", 0)], _delta(1, [0])) == 1  # not stuck


def test_full_delta_replaces_the_map(tmp_path, database_url):
    store = Store(tmp_path, database_url=database_url)
    store.create_session("s", "t", "n", "stream", "open", {}, {}, _NEW)
    store.commit_frames("s", 0, [_frame("s", 0)], _delta(1, [0, 1], [1, 2]))
    full = dataclasses.replace(_delta(2, [0], [5], header=True), full=True)
    store.commit_frames("s", 1, [_frame("s", 0)], full, replace_all=True)
    assert store.load_map_parts("s") == (2, _parts(2, [_f(0, 2)], [_lm(5, 2)], 2), {0: _EYE})
    assert store.load_map_changes("s", 1) is None  # rewritten since: a catch-up cannot know
    assert store.load_map_changes("s", 2)[0] == 2


def test_a_version_0_database_is_migrated(tmp_path, kitti_camera):
    from mapping.landmark_map import LandmarkMap
    from tests.mapping.drives import STATIC_CARS, ego_pose, observe

    m = LandmarkMap(kitti_camera)
    for k in range(8):
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), STATIC_CARS))
    with sqlite3.connect(tmp_path / "selfsup3d.sqlite") as conn:
        conn.executescript(_SCHEMA_V0)
        conn.execute(
            "INSERT INTO sessions (id, tenant, name, kind, status, camera, options, created, "
            "updated, version, map_state, map_revision) VALUES "
            "('s', 't', 'n', 'stream', 'open', '{}', '{}', 0, 0, 3, ?, ?)",
            (encode_state(m.to_state()), m.revision),
        )
    store = Store(tmp_path)
    version, parts, poses = store.load_map_parts("s")
    assert version == 3 and poses == {}  # no frame rows: each record kept its pose
    assert LandmarkMap.from_parts(parts, poses).to_state() == m.to_state()
    assert _versions(store.db_path) == (SCHEMA_VERSION, HEAD)
    Store(tmp_path)  # opening again is a no-op
    assert store.load_map_parts("s")[0] == 3
    assert store.get_session("s").map_revision == m.revision


def _versions(db_path: Path) -> tuple[int, str | None]:
    """(PRAGMA user_version, Alembic revision) of a SQLite store."""
    with sqlite3.connect(db_path) as conn:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master")}
        revision = None
        if "alembic_version" in tables:
            revision = conn.execute("SELECT version_num FROM alembic_version").fetchone()[0]
        return conn.execute("PRAGMA user_version").fetchone()[0], revision


def _stored_map_frames(store: Store) -> list[dict]:
    """The map frame records as the store holds them."""
    with store.engine.connect() as conn:
        return [decode_state(s) for s in conn.execute(select(map_frames.c.state)).scalars()]


def _assert_alike(a, b, where: str = "state") -> None:
    """a == b, but floats (and the base64 float64 ``obs`` arrays of map states) to 1e-9."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            if key == "obs" and isinstance(a[key], str):
                x, y = (np.frombuffer(base64.b64decode(v)) for v in (a[key], b[key]))
                assert x.shape == y.shape and np.allclose(x, y, 1e-9, 1e-9, True), where
            else:
                _assert_alike(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list | tuple) and isinstance(b, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_alike(x, y, f"{where}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert np.isclose(a, b, 1e-9, 1e-9, equal_nan=True), where
    else:
        assert a == b, where


def _canonical(records) -> list[str]:
    return sorted(json.dumps(r, sort_keys=True) for r in records)


@pytest.mark.parametrize("layout", ["complete", "without run-time model tables"])
def test_a_version_1_store_made_by_the_previous_code_is_upgraded(tmp_path, kitti_camera, layout):
    """tests/service/data/store_v1.sqlite was written by the sqlite3 Store before Alembic
    (user_version 1): session s1 (tenant-a), frames 0 and 1 of STATIC_CARS and their map,
    the builtin model active for tenant-a. Early version-1 stores lacked the model tables."""
    from mapping.landmark_map import LandmarkMap
    from mapping.map.config import MapConfig
    from tests.mapping.drives import STATIC_CARS, ego_pose, observe

    db = tmp_path / "selfsup3d.sqlite"
    shutil.copy(DATA / "store_v1.sqlite", db)
    with sqlite3.connect(db) as conn:
        if layout != "complete":
            conn.executescript("DROP TABLE model_activations; DROP TABLE model_failures; "
                               "DROP INDEX frames_image;")  # fmt: skip
        raw = {t: _canonical(decode_state(r[0]) for r in conn.execute(f"SELECT state FROM {t}")
                             if r[0] is not None) for t in ("map_frames", "map_landmarks")}  # fmt: skip
    assert _versions(db) == (1, None)
    store = Store(tmp_path)
    assert _versions(db) == (SCHEMA_VERSION, HEAD)
    session = store.get_session("s1")
    assert (session.tenant, session.version, session.map_revision, session.frame_count) == (
        "tenant-a", 2, 2, 2)  # fmt: skip
    assert [s.id for s in store.list_sessions("tenant-a")] == ["s1"]
    version, parts, poses = store.load_map_parts("s1")
    header = decode_part(parts.header)
    assert (parts.revision, parts.next_id) == (2, 3) and "revision" not in header
    # The map as it was made then: with the settings stored in its header (the defaults of
    # that time; labels.max_truncated, for one, has changed since).
    reference = LandmarkMap(kitti_camera, MapConfig.from_dict(header["config"]))
    for k in (0, 1):
        detections = observe(kitti_camera, ego_pose(k), STATIC_CARS)
        reference.add_frame(k, ego_pose(k), detections)
        frame = store.get_frame("s1", k)
        assert frame.detections == [d.as_dict() for d in detections]
        assert np.allclose(np.reshape(frame.T_world_cam, (4, 4)), ego_pose(k))
    assert version == 2 and len(parts.landmarks) == 3
    # The map's frame records lost their pose ("T") to the frame rows; read, the frame rows
    # give it with them.
    assert not any({"T", "T_world_cam"} & set(r) for r in _stored_map_frames(store))
    renamed = [{("T_world_cam" if k == "T" else k): v for k, v in json.loads(r).items()}
               for r in raw["map_frames"]]  # fmt: skip
    frames = [{**decode_part(f.record), "T_world_cam": poses[f.index][:12]} for f in parts.frames]
    landmarks = [
        {**{k: v for k, v in lm.fields().items() if k != "obs_rows"},
         "obs": base64.b64encode(lm.rows()).decode("ascii")}
        for lm in parts.landmarks
    ]  # fmt: skip
    assert (_canonical(frames), _canonical(landmarks)) == (
        _canonical(renamed),
        raw["map_landmarks"],
    )
    stored = LandmarkMap.from_parts(parts, poses)
    # The stored map was computed on another machine: equal up to the last bits of its floats.
    _assert_alike(stored.to_state(), reference.to_state())
    for k in (0, 1):  # the labels survive
        _assert_alike(
            [d.as_dict() for d in stored.labels_for_frame(k)],
            [d.as_dict() for d in reference.labels_for_frame(k)],
        )
    assert store.active_model("tenant-a") == "builtin"
    store.set_active_model("tenant-a", "builtin")  # the run-time model tables are there
    store.fail_model("other", "x")
    assert store.failed_models() == {"other"}
    assert store.commit_frames("s1", 2, [_frame("s1", 2)], _delta(3, [2])) == 3
    Store(tmp_path)  # at head: opening again changes nothing
    assert _versions(db) == (SCHEMA_VERSION, HEAD) and store.session_version("s1") == 3


def test_a_newer_schema_is_refused(tmp_path, database_url):
    store = Store(tmp_path, database_url=database_url)
    store.create_session("s", "t", "n", "stream", "open", {}, {}, _NEW)
    with store.engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '9999'"))
    with pytest.raises(SchemaTooNew, match="9999 is newer than this service knows"):
        Store(tmp_path, database_url=database_url)
    with store.engine.begin() as conn:  # nothing was changed by the refusal
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == "9999"
        assert conn.execute(text("SELECT COUNT(*) FROM sessions")).scalar() == 1


def test_a_newer_store_from_before_alembic_is_refused(tmp_path):
    with sqlite3.connect(tmp_path / "selfsup3d.sqlite") as conn:
        conn.executescript(_SCHEMA_V0)
        conn.execute("PRAGMA user_version = 7")
    with pytest.raises(SchemaTooNew, match="version 7 is newer"):
        Store(tmp_path)


def test_stores_opened_at_once_migrate_once(tmp_path, database_url):
    """Processes starting together on a new database (``--workers 4``, replicas): the
    migration runs once, under the writer lock (SQLite) or an advisory lock (PostgreSQL)."""
    errors: list[BaseException] = []

    def open_store() -> None:
        try:
            Store(tmp_path, database_url=database_url, fsync=False).close()
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=open_store) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    assert errors == []
    store = Store(tmp_path, database_url=database_url)
    with store.engine.connect() as conn:
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalars().all() == [
            HEAD
        ]


def test_the_revisions_downgrade_and_upgrade_again(tmp_path, database_url):
    from alembic import command

    from service.store.migrate import _config

    store = Store(tmp_path, database_url=database_url)
    store.create_session("s", "t", "n", "stream", "open", {}, {}, _NEW)
    with store.engine.begin() as conn:
        command.downgrade(_config(conn), "0001")
        assert "model_failures" not in inspect(conn).get_table_names()
    Store(tmp_path, database_url=database_url)  # back to the head, the rows intact
    assert store.get_session("s").version == 0 and store.failed_models() == set()
    with store.engine.begin() as conn:
        command.downgrade(_config(conn), "base")
        assert inspect(conn).get_table_names() == ["alembic_version"]


def test_commits_of_one_session_are_ordered_across_stores(tmp_path, database_url):
    """Two stores ("processes") × two threads commit frames of one session as fast as they
    can: each commit that succeeds got the next version (the row lock orders them; a loser
    sees VersionConflict and retries on the fresh version), none is lost or doubled."""
    stores = [Store(tmp_path, database_url=database_url, fsync=False) for _ in range(2)]
    stores[0].create_session("s", "t", "n", "stream", "open", {}, {}, _delta(0))
    versions: list[int] = []
    conflicts = [0]
    next_index = iter(range(40))
    lock = threading.Lock()

    def worker(store: Store) -> None:
        while True:
            with lock:
                k = next(next_index, None)
            if k is None:
                return
            while True:
                seen = store.session_version("s")
                try:
                    v = store.commit_frames("s", seen, [_frame("s", k)], _delta(seen + 1, [k]))
                except VersionConflict:
                    with lock:
                        conflicts[0] += 1
                    continue
                with lock:
                    versions.append(v)
                break

    threads = [threading.Thread(target=worker, args=(s,)) for s in stores for _ in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    assert sorted(versions) == list(range(1, 41))
    assert stores[1].session_version("s") == 40
    assert stores[1].frame_indices("s") == list(range(40))
    _, parts, _ = stores[0].load_map_parts("s")
    assert parts.revision == 40 and sorted(f.index for f in parts.frames) == list(range(40))
    changes = stores[1].load_map_changes("s", 39)[1].frames
    assert len(changes) == 1  # exactly one commit wrote version 40


def test_the_database_url_picks_the_engine(tmp_path):
    assert resolve_url(tmp_path, None).get_backend_name() == "sqlite"
    url = resolve_url(tmp_path, "postgresql://u:secret@db.example:5432/labels")
    assert url.drivername == "postgresql+psycopg" and url.database == "labels"
    with pytest.raises(ValueError, match="expected postgresql") as info:
        resolve_url(tmp_path, "mysql://u:secret@db.example/labels")
    assert "secret" not in str(info.value)
    with database("postgresql") as url:  # (trust auth: any password is accepted)
        with_password = make_url(url).set(password="s3cret-pw").render_as_string(False)
        store = Store(tmp_path, database_url=SecretStr(with_password))
        assert store.engine.dialect.name == "postgresql" and "s3cret-pw" not in store.url
        store.close()


def test_blobs_are_content_addressed(tmp_path):
    store = Store(tmp_path)
    sha = store.put_blob(b"abc")
    assert store.put_blob(b"abc") == sha and store.get_blob(sha) == b"abc"
    assert not list(store.blob_path(sha).parent.glob(".tmp-*"))


@pytest.mark.parametrize(
    ("engine", "blob_store"),
    [("sqlite", "directory"), ("postgresql", "directory"), ("postgresql", "postgres")],
)
def test_deleting_a_session_deletes_the_blobs_only_it_named(tmp_path, engine, blob_store):
    with database(engine) as url:
        store = Store(tmp_path, database_url=url, blob_store=blob_store, fsync=False)
        shared, own, model = (store.put_blob(b) for b in (b"shared", b"own", b"model"))
        assert store.put_blob(b"own") == own and store.get_blob(own) == b"own"
        assert store.blob_path(own).read_bytes() == b"own"  # a file, for onnxruntime
        store.add_model("t", "m1", "m", model, 5)
        for sid, shas in (("gone", (shared, own, model)), ("kept", (shared,))):
            store.create_session(sid, "t", "n", "stream", "open", {}, {}, _NEW)
            rows = [_frame(sid, k) for k in range(len(shas))]
            rows = [FrameRecord(**{**r.__dict__, "image_sha": sha, "image_ext": "png"})
                    for r, sha in zip(rows, shas, strict=True)]  # fmt: skip
            store.commit_frames(sid, 0, rows, _delta(1, range(len(shas))))
        assert store.delete_session("gone") == 1  # own: no other frame or model names it
        assert store.get_blob(shared) == b"shared" and store.get_blob(model) == b"model"
        with pytest.raises(FileNotFoundError):
            store.get_blob(own)
        with pytest.raises(BlobMissing):  # a frame naming the deleted blob must write it again
            store.commit_frames("kept", 1, [FrameRecord(**{**_frame("kept", 5).__dict__,
                                "image_sha": own, "image_ext": "png"})], _delta(2, [5]))  # fmt: skip
        assert store.put_blob(b"own") == own
        assert store.commit_frames("kept", 1, [FrameRecord(**{**_frame("kept", 5).__dict__,
                                   "image_sha": own, "image_ext": "png"})], _delta(2, [5])) == 2  # fmt: skip
        on_disk = {p.name for p in (tmp_path / "blobs").glob("*/*")}
        assert on_disk == (set() if blob_store == "postgres" else {shared, own, model})
        store.close()


def test_the_postgres_blob_store_needs_postgresql(tmp_path):
    with pytest.raises(ValueError, match="needs the PostgreSQL engine"):
        Store(tmp_path, blob_store="postgres")
    with pytest.raises(ValueError, match="expected one of"):
        Store(tmp_path, blob_store="s3")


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


def test_a_revision_4_store_upgrades_to_the_pose_stored_once(tmp_path, kitti_camera, database_url):
    """0005 on both engines: a store at 0004 (``frames.pose``, the map's frame records with
    their pose under "T") upgrades to ``frames.T_world_cam`` and records without a pose, and
    the map reads back the same; the downgrade restores the old layout."""
    from alembic import command

    from mapping.landmark_map import LandmarkMap
    from service.sessions import FrameInput, SessionService
    from service.store.migrate import _config
    from tests.mapping.drives import STATIC_CARS, ego_pose, observe

    service = SessionService(Store(tmp_path, database_url=database_url), registry=None)
    sid = service.create("t", "drive", kitti_camera).id
    for k in range(6):
        detections = observe(kitti_camera, ego_pose(k), STATIC_CARS)
        service.add_frame("t", sid, FrameInput(k, 0.1 * k, ego_pose(k).ravel().tolist(), None,
                                                detections))  # fmt: skip
    reference = service._maps.get(sid)[1].to_state()
    store = service.store
    with store._write() as conn:
        command.downgrade(_config(conn), "0004")
    with store.engine.connect() as conn:
        assert "pose" in {c["name"] for c in inspect(conn).get_columns("frames")}
    old = _stored_map_frames(store)
    assert len(old) == 6 and all(r["T"] == ego_pose(r["index"])[:3].ravel().tolist() for r in old)
    store.close()
    upgraded = Store(tmp_path, database_url=database_url)
    with upgraded.engine.connect() as conn:
        columns = {c["name"] for c in inspect(conn).get_columns("frames")}
        revision = conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
    assert revision == HEAD and "T_world_cam" in columns and "pose" not in columns
    assert not any({"T", "T_world_cam"} & set(r) for r in _stored_map_frames(upgraded))
    assert upgraded.get_frame(sid, 4).T_world_cam == ego_pose(4).ravel().tolist()
    _, parts, poses = upgraded.load_map_parts(sid)
    assert LandmarkMap.from_parts(parts, poses).to_state() == reference
