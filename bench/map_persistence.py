"""Map persistence cost per frame vs session length: full state (old) vs delta (current).

    OMP_NUM_THREADS=1 python bench/map_persistence.py [--frames 5000] [--checkpoints 100 1000 5000]

A long drive (1 m/frame past a parked car every 8 m on both sides, the simulated noisy
detector of :mod:`mapping.benchmark.simulate`) is replayed through the real :class:`service.store.Store`:
every frame is committed with its frame row and the map's ``take_delta()``, exactly as the
service does. At each checkpoint the next few frames are also persisted the old way — the
whole ``to_state()`` as zlib JSON in the session row, in a transaction with the frame row, in
a second database with the same SQLite settings — and a cold load of the map (a cache miss:
store → map) is timed both ways.

Printed: ms per frame for the persist step (state/delta building + encoding + commit) and
bytes written per frame, old vs new, at each checkpoint; cold-load ms.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from map_scaling import CAMERA, ground_truth, parked_cars, pose

from mapping.benchmark.simulate import SimulatedDetector
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig
from service.store import FrameRecord, Store, decode_state, encode_state

_OLD_SCHEMA = """
CREATE TABLE sessions (id TEXT PRIMARY KEY, version INTEGER NOT NULL, map_state BLOB);
CREATE TABLE frames (session_id TEXT NOT NULL, idx INTEGER NOT NULL, detections TEXT NOT NULL,
                     PRIMARY KEY (session_id, idx));
"""


def _plain(value):
    """numpy scalars (the simulator's ground-truth ids) → Python numbers."""
    return json.loads(json.dumps(value, default=lambda x: x.item()))


def _row(k: int, dets) -> FrameRecord:
    return FrameRecord("s", k, 0.1 * k, pose(k).ravel().tolist(), None, None,
                       _plain([d.as_dict() for d in dets]), "precomputed", None, f"h{k}", 0.0)  # fmt: skip


def _old_persist(conn: sqlite3.Connection, m: LandmarkMap, k: int, row: FrameRecord) -> int:
    blob = encode_state(m.to_state())
    conn.execute("BEGIN IMMEDIATE")
    conn.execute("INSERT OR REPLACE INTO frames VALUES ('s', ?, ?)", (k, str(row.detections)))
    conn.execute("UPDATE sessions SET version = version + 1, map_state = ? WHERE id = 's'",
                 (blob,))  # fmt: skip
    conn.execute("COMMIT")
    return len(blob)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=5000)
    parser.add_argument("--checkpoints", type=int, nargs="+", default=[100, 1000, 5000])
    parser.add_argument("--samples", type=int, default=5, help="old-way frames per checkpoint")
    parser.add_argument("--no-fsync", action="store_true", help="synchronous=NORMAL, no fsync")
    args = parser.parse_args()
    checkpoints = sorted(c for c in args.checkpoints if c <= args.frames)
    fsync = not args.no_fsync
    cars = parked_cars(int(args.frames / 4) + 40, 8.0, start=10.0)
    det = SimulatedDetector(CAMERA, seed=2)
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(Path(tmp) / "new", fsync=fsync)
        m = LandmarkMap(CAMERA, MapConfig())
        store.create_session("s", "t", "bench", "stream", "open", CAMERA.as_dict(), {},
                             m.take_delta(full=True))  # fmt: skip
        old = sqlite3.connect(Path(tmp) / "old.sqlite", isolation_level=None)
        old.execute("PRAGMA journal_mode=WAL")
        old.execute(f"PRAGMA synchronous={'FULL' if fsync else 'NORMAL'}")
        old.executescript(_OLD_SCHEMA)
        old.execute("INSERT INTO sessions VALUES ('s', 0, NULL)")
        version, new_ms, new_bytes, results = 0, [], [], []
        for k in range(args.frames):
            dets = det.detect(ground_truth(pose(k), cars))
            row = _row(k, dets)
            m.add_frame(k, pose(k), dets)
            t0 = time.perf_counter()
            delta = m.take_delta()
            version = store.commit_frames("s", version, [row], delta)
            new_ms.append(1000 * (time.perf_counter() - t0))
            new_bytes.append(
                sum(len(f.record) for f in delta.frames)
                + sum(len(lm.fused) + len(lm.rows()) for lm in delta.landmarks)
                + len(delta.header or b"")
            )
            n = k + 1
            if n in checkpoints:
                old_ms, old_bytes = [], 0
                for _ in range(args.samples):
                    t0 = time.perf_counter()
                    old_bytes = _old_persist(old, m, k, row)
                    old_ms.append(1000 * (time.perf_counter() - t0))
                t0 = time.perf_counter()
                _, parts, poses = store.load_map_parts("s")
                LandmarkMap.from_parts(parts, poses)
                load_new = 1000 * (time.perf_counter() - t0)
                t0 = time.perf_counter()
                blob = old.execute("SELECT map_state FROM sessions").fetchone()[0]
                LandmarkMap.from_state(decode_state(blob))
                load_old = 1000 * (time.perf_counter() - t0)
                window = slice(max(0, n - 50), n)  # the last 50 frames' delta commits
                results.append((n, len(m), float(np.median(old_ms)), old_bytes,
                                float(np.median(new_ms[window])),
                                float(np.mean(new_bytes[window])), load_old, load_new))  # fmt: skip
                print(f"  … {n} frames done", file=sys.stderr, flush=True)
        old.close()
    print(f"fsync: {fsync}")
    print("| frames | landmarks | old persist ms/frame | old bytes/frame | new persist ms/frame "
          "| new bytes/frame | cold load old ms | cold load new ms |")  # fmt: skip
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, n_lm, oms, ob, nms, nb, lo, ln in results:
        print(
            f"| {n} | {n_lm} | {oms:.2f} | {ob:,} | {nms:.2f} | {nb:,.0f} | {lo:.0f} | {ln:.0f} |"
        )


if __name__ == "__main__":
    main()
