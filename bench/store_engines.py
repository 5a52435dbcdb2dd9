"""Frame commit cost on both store engines: SQLite (WAL, the default) and PostgreSQL.

    OMP_NUM_THREADS=1 python bench/store_engines.py [--frames 300] [--postgres URL]

One simulated drive (a parked car every 8 m on both sides, the noisy detector of
:mod:`mapping.benchmark.simulate`) is run through the landmark map once; its frame rows and map deltas
(``take_delta()``, what the service commits per frame) are then replayed through the real
:class:`service.store.Store` on each engine, with fsync on and off (SQLite ``synchronous``
FULL/NORMAL, PostgreSQL ``synchronous_commit`` on/off). Timed: ``commit_frames`` alone, one
frame per call from one thread (no group commit), and the reads a frame request makes
(``session_version`` + ``get_frame``). PostgreSQL runs in a fresh database, dropped after.

Printed: a markdown table, ms per commit (median, p95) and per read pair (median).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import psycopg
from sqlalchemy.engine import make_url

sys.path.insert(0, str(Path(__file__).resolve().parent))
from map_scaling import CAMERA, ground_truth, parked_cars, pose

from mapping.benchmark.simulate import SimulatedDetector
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig
from mapping.map.delta import MapDelta
from service.store import FrameRecord, Store


def _plain(value):
    """numpy scalars (the simulator's ground-truth ids) → Python numbers."""
    return json.loads(json.dumps(value, default=lambda x: x.item()))


def drive(frames: int) -> tuple[MapDelta, list[tuple[FrameRecord, MapDelta]]]:
    """(initial full delta, [(frame row, delta)]) of one simulated drive."""
    cars = parked_cars(int(frames / 4) + 40, 8.0, start=10.0)
    det = SimulatedDetector(CAMERA, seed=2)
    m = LandmarkMap(CAMERA, MapConfig())
    initial = m.take_delta(full=True)
    steps = []
    for k in range(frames):
        dets = det.detect(ground_truth(pose(k), cars))
        m.add_frame(k, pose(k), dets)
        row = FrameRecord("s", k, 0.1 * k, pose(k).ravel().tolist(), None, None,
                          _plain([d.as_dict() for d in dets]), "precomputed", None, f"h{k}",
                          0.0)  # fmt: skip
        steps.append((row, m.take_delta()))
    return initial, steps


def replay(store: Store, initial: dict, steps) -> tuple[list[float], list[float]]:
    store.create_session("s", "t", "bench", "stream", "open", CAMERA.as_dict(), {}, initial)
    version, commits, reads = 0, [], []
    for row, delta in steps:
        t0 = time.perf_counter()
        version = store.commit_frames("s", version, [row], delta)
        commits.append(1000 * (time.perf_counter() - t0))
        t0 = time.perf_counter()
        store.session_version("s")
        store.get_frame("s", row.index)
        reads.append(1000 * (time.perf_counter() - t0))
    return commits, reads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--postgres", default="postgresql://postgres@127.0.0.1:5432/postgres",
                        help="server to create the bench database on")  # fmt: skip
    args = parser.parse_args()
    initial, steps = drive(args.frames)
    rows = []
    for engine in ("sqlite", "postgresql"):
        for fsync in (True, False):
            with tempfile.TemporaryDirectory() as tmp:
                url, name = None, f"selfsup3d_bench_{uuid.uuid4().hex[:8]}"
                if engine == "postgresql":
                    with psycopg.connect(args.postgres, autocommit=True) as admin:
                        admin.execute(f'CREATE DATABASE "{name}"')
                    url = make_url(args.postgres).set(database=name).render_as_string(False)
                store = Store(tmp, fsync=fsync, database_url=url)
                try:
                    commits, reads = replay(store, initial, steps)
                finally:
                    store.close()
                    if url:
                        with psycopg.connect(args.postgres, autocommit=True) as admin:
                            admin.execute(f'DROP DATABASE "{name}" WITH (FORCE)')
            rows.append((engine, fsync, np.median(commits), np.percentile(commits, 95),
                         np.median(reads)))  # fmt: skip
            print(f"  … {engine} fsync={fsync} done", file=sys.stderr, flush=True)
    print(f"frames: {args.frames} (one commit each, one thread)")
    print("| engine | fsync | commit ms (median) | commit ms (p95) | reads ms (median) |")
    print("|---|---|---:|---:|---:|")
    for engine, fsync, median, p95, read in rows:
        print(f"| {engine} | {'on' if fsync else 'off'} | {median:.2f} | {p95:.2f} | {read:.2f} |")


if __name__ == "__main__":
    main()
