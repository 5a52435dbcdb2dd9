"""A landmark's observation rows in appended runs (``map_observations``, revision 0006), on
both engines: a long track costs each frame its new rows, readers catching up and loading
get the map back exactly, and a revision-5 store upgrades to the runs and back."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from sqlalchemy import func, inspect, select

from bench.track_length import written
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig
from service.sessions import FrameInput, SessionService
from service.store import FrameRecord, Store, decode_state
from service.store.tables import map_landmarks, map_observations
from tests.mapping.drives import STATIC_CARS, ego_pose, observe
from tests.service.conftest import ROOT

FRAMES = 240


def _lead_car(k: int) -> list:
    """A car 15 m ahead, driving with the camera (world frame), and the parked cars."""
    return [(9, np.array([0.5, 1.6, 15.0 + k]), 0.0), *STATIC_CARS]


def _frame(camera, k: int) -> FrameInput:
    T = ego_pose(k)
    return FrameInput(k, 0.1 * k, T.ravel().tolist(), None, observe(camera, T, _lead_car(k)))


def test_a_long_track_writes_its_new_rows_and_every_reader_gets_the_map(
    tmp_path, kitti_camera, database_url
):
    """Two services on one store take the frames in turn (each catches up with the other's
    commits through ``load_map_changes``, i.e. partial landmark records); the bytes a frame
    writes do not grow with the lead car's track, and both maps, a map loaded from the parts
    and a map fed the same frames directly are the same."""
    store_a = Store(tmp_path, database_url=database_url, fsync=False)
    store_b = Store(tmp_path, database_url=database_url, fsync=False)
    a, b = SessionService(store_a, registry=None), SessionService(store_b, registry=None)
    sid = a.create("t", "drive", kitti_camera).id
    direct = LandmarkMap(kitti_camera, MapConfig())
    per_frame = []
    for k in range(FRAMES):
        frame = _frame(kitti_camera, k)
        (a if k % 2 == 0 else b).add_frame("t", sid, frame)
        direct.add_frame(k, ego_pose(k), frame.detections)
        per_frame.append(written(store_a, sid, store_a.session_version(sid)))
    lead = max(direct.state.landmarks.values(), key=lambda lm: lm.n_obs)
    assert lead.n_obs >= FRAMES - 5  # one landmark followed all along
    # Flat, not linear in the track: the last frames write about what the early ones did.
    assert np.mean(per_frame[-20:]) < 1.5 * np.mean(per_frame[20:40])
    with store_a.engine.connect() as conn:
        runs = conn.execute(
            select(func.count()).where(
                map_observations.c.session_id == sid,
                map_observations.c.landmark_id == lead.id,
            )
        ).scalar()
        part = decode_state(
            conn.execute(
                select(map_landmarks.c.state).where(
                    map_landmarks.c.session_id == sid, map_landmarks.c.landmark_id == lead.id
                )
            ).scalar()
        )
    assert runs > FRAMES // 2 and "obs" not in part and part["obs_rows"] == lead.n_obs
    reference = direct.to_state()
    for service in (a, b):
        assert service._maps.get(sid)[1].to_state() == reference
    _, parts, poses = store_b.load_map_parts(sid)
    assert LandmarkMap.from_parts(parts, poses).to_state() == reference
    # A cached copy that lacks rows a partial record continues (here: cut short by hand)
    # cannot take the delta: the service reloads the map instead of failing the frame.
    _, cached = b._maps.get(sid)
    cached.state.landmarks[lead.id].obs = cached.state.landmarks[lead.id].obs[:10]
    frame = _frame(kitti_camera, FRAMES)
    a.add_frame("t", sid, frame)
    direct.add_frame(FRAMES, ego_pose(FRAMES), frame.detections)
    assert b._maps.get(sid)[1].to_state() == direct.to_state()
    a.store.close()
    b.store.close()


def _row(session_id: str, k: int, tag: str) -> FrameRecord:
    return FrameRecord(session_id, k, 0.1 * k, ego_pose(k).ravel().tolist(), None, None, [],
                       "precomputed", None, f"{tag}{k}", 0.0)  # fmt: skip


def test_a_replaced_frame_rewrites_the_runs_of_its_landmarks(tmp_path, kitti_camera, database_url):
    """A frame replaced in the map (rows removed from the middle of every track it observed)
    sends those landmarks whole: their runs are replaced, and the map still loads the same."""
    store = Store(tmp_path, database_url=database_url, fsync=False)
    m = LandmarkMap(kitti_camera, MapConfig())
    store.create_session("s", "t", "n", "stream", "open", kitti_camera.as_dict(), {},
                         m.take_delta(full=True))  # fmt: skip
    version = store.session_version("s")
    for k in range(30):
        m.add_frame(k, ego_pose(k), _frame(kitti_camera, k).detections)
        delta = m.take_delta()
        if k > 3:
            assert all(lm.obs_from > 0 for lm in delta.landmarks)
        version = store.commit_frames("s", version, [_row("s", k, "h")], delta)
    m.add_frame(10, ego_pose(10), [])
    delta = m.take_delta()
    assert delta.landmarks and all(lm.obs_from == 0 for lm in delta.landmarks)
    version = store.commit_frames("s", version, [_row("s", 10, "empty")], delta)
    m.add_frame(30, ego_pose(30), _frame(kitti_camera, 30).detections)  # appends again
    version = store.commit_frames("s", version, [_row("s", 30, "h")], m.take_delta())
    _, parts, poses = store.load_map_parts("s")
    assert LandmarkMap.from_parts(parts, poses).to_state() == m.to_state()
    with store.engine.connect() as conn:
        firsts = conn.execute(
            select(map_observations.c.first_row).where(map_observations.c.session_id == "s")
        ).scalars().all()  # fmt: skip
    assert sorted(firsts).count(0) == len(m)  # one run from row 0 per landmark, the rest after
    store.close()


def test_a_revision_5_store_upgrades_to_observation_runs(tmp_path, kitti_camera, database_url):
    """0006 on both engines: parts that hold their rows (``"obs"``) move them into one run
    each, the map reads back the same, and the downgrade folds them back."""
    from alembic import command

    from service.store.migrate import HEAD, _config

    service = SessionService(Store(tmp_path, database_url=database_url), registry=None)
    sid = service.create("t", "drive", kitti_camera).id
    for k in range(12):
        service.add_frame("t", sid, _frame(kitti_camera, k))
    reference = service._maps.get(sid)[1].to_state()
    store = service.store
    with store._write() as conn:
        command.downgrade(_config(conn), "0005")
    with store.engine.connect() as conn:
        assert "map_observations" not in inspect(conn).get_table_names()
        parts = [decode_state(s) for s in conn.execute(
            select(map_landmarks.c.state).where(map_landmarks.c.state.is_not(None))).scalars()]  # fmt: skip
    assert parts and all("obs" in p and "obs_rows" not in p for p in parts)
    store.close()
    upgraded = Store(tmp_path, database_url=database_url)
    with upgraded.engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT version_num FROM alembic_version").scalar() == HEAD
        parts = [decode_state(s) for s in conn.execute(
            select(map_landmarks.c.state).where(map_landmarks.c.state.is_not(None))).scalars()]  # fmt: skip
        runs = conn.execute(select(func.count()).select_from(map_observations)).scalar()
    assert all("obs" not in p and p["obs_rows"] > 0 for p in parts) and runs == len(parts)
    _, parts, poses = upgraded.load_map_parts(sid)
    assert LandmarkMap.from_parts(parts, poses).to_state() == reference
    # The upgraded store carries on: the next frames append runs to the moved rows.
    service = SessionService(upgraded, registry=None)
    direct = LandmarkMap.from_state(reference)
    for k in range(12, 16):
        frame = _frame(kitti_camera, k)
        service.add_frame("t", sid, frame)
        direct.add_frame(k, ego_pose(k), frame.detections)
    service._maps.clear()
    assert service._maps.get(sid)[1].to_state() == direct.to_state()
    upgraded.close()


def test_the_track_length_bench_prints_runs_against_whole_records():
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "track_length.py"), "--frames", "80", "--at", "40,80",
         "--window", "10"],
        capture_output=True, text=True, timeout=300, check=True,
    ).stdout  # fmt: skip
    rows = [
        line for line in out.splitlines() if line.startswith("| 40 ") or line.startswith("| 80 ")
    ]
    assert len(rows) == 2
    ratio_kb = [float(r.split("|")[-2].strip().rstrip("×")) for r in rows]
    assert ratio_kb[1] > ratio_kb[0] > 1.0  # whole records grow with the track, runs do not


def test_background_frames_leave_labels_for_when_they_are_asked(
    tmp_path, kitti_camera, monkeypatch
):
    """A drive-log job's frames (``background=True``) compute no labels at commit (nobody
    reads that answer; with ``existence.enabled`` each would re-collect the whole drive's
    evidence); asked for afterwards, they are the labels a streamed session gives."""
    calls = []
    real = LandmarkMap.labels_for_frame

    def counted(self, index):
        calls.append(index)
        return real(self, index)

    monkeypatch.setattr(LandmarkMap, "labels_for_frame", counted)
    service = SessionService(Store(tmp_path, fsync=False), registry=None)
    job = service.create("t", "job", kitti_camera).id
    stream = service.create("t", "stream", kitti_camera).id
    for k in range(20):
        service.add_frame("t", job, _frame(kitti_camera, k), background=True)
    assert calls == []
    for k in range(20):
        streamed = service.add_frame("t", stream, _frame(kitti_camera, k))
    assert len(calls) == 20
    for k in (0, 9, 19):
        asked = service.labels("t", job, k)[2]
        again = service.labels("t", stream, k)[2]
        assert [d.as_dict() for d in asked] == [d.as_dict() for d in again]
    assert [d.as_dict() for d in streamed.labels] == [d.as_dict() for d in again]
    service.store.close()


def test_the_session_frame_cost_bench_defers_existence_labels():
    def run(config: str) -> str:
        return subprocess.run(
            [sys.executable, str(ROOT / "bench" / "session_frame_cost.py"), "--frames", "40",
             "--at", "20,40", "--window", "10", "--config", config],
            capture_output=True, text=True, timeout=300, check=True,
        ).stdout  # fmt: skip

    deferred, computed = run('{"existence": {"enabled": true}}'), run("{}")
    assert "labels in the answers: deferred" in deferred
    assert "labels in the answers: computed" in computed
    for out in (deferred, computed):
        assert sum(line.startswith(("| 20 ", "| 40 ")) for line in out.splitlines()) == 2
        assert "asked for afterwards" in out and "(0 labels)" not in out
