"""What a frame costs the map and the store against the length of the tracks it extends.

    python bench/track_length.py [--frames 3000] [--at 100,300,1000,3000] [--window 50]

A drive the fleet records all day: the camera follows a lead car 15 m ahead for the whole
drive (one landmark observed in every frame) and passes parked cars, 20 m apart on both
sides (each observed for about 57 frames). Every frame goes through one
:class:`~mapping.landmark_map.LandmarkMap` (``add_frame``, ``labels_for_frame``,
``take_delta``) and is committed to a SQLite store (fsync off: the CPU, not the disk) twice,
into two sessions, interleaved frame by frame:

* **runs** — the delta as the map gives it: a landmark that gained observations sends its
  new rows, which the store appends as a run (``map_observations``);
* **whole** — the same delta with every touched landmark's part holding all its rows, which
  the store writes as one run, plus the JSON + zlib encoding of each such landmark's
  complete record (``mapping.map.landmark_record.to_record``) that the store did before:
  what each frame cost before the rows were appended.

Prints, in windows of ``--window`` frames ending at each ``--at`` frame: the map's CPU per
frame, and for each way of storing it the CPU of encoding and committing and the bytes the
commit wrote (landmark parts and observation runs), and the ratio whole / runs.
``--config`` sets map options: the opt-in evidence-based existence
(``{"existence": {"enabled": true}}``) recomputes every landmark's evidence over every frame at
each revision, so its map CPU grows with the drive.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sqlalchemy import func, select  # noqa: E402

from bench.map_scaling import CAMERA, ground_truth, pose  # noqa: E402
from mapping.contracts.detections import Detection  # noqa: E402
from mapping.landmark_map import LandmarkMap  # noqa: E402
from mapping.map.config import MapConfig  # noqa: E402
from mapping.map.delta import LandmarkPart  # noqa: E402
from mapping.map.landmark_record import to_record  # noqa: E402
from service.store import FrameRecord, Store, encode_state  # noqa: E402
from service.store.tables import map_landmarks, map_observations  # noqa: E402


def cars(k: int) -> np.ndarray:
    """(N, 4: x, y, z, yaw, world) the lead car 15 m ahead at frame ``k`` and the parked cars
    near the camera, 20 m apart on each side (the camera drives 1 m a frame along +z)."""
    first = (k // 20) * 20.0
    parked = [[side, 1.6, z + offset, yaw] for z in np.arange(first, first + 80.0, 20.0)
              for side, offset, yaw in ((-4.5, 0.0, np.pi / 2), (4.5, 10.0, -np.pi / 2))]  # fmt: skip
    return np.array([[0.3, 1.6, k + 15.0, 0.0], *parked])


def detections(k: int, rng: np.random.Generator) -> list[Detection]:
    """The cars in view at frame ``k``, each placed 2 % (σ) too near or far along its ray,
    score 0.9."""
    out = []
    for d in ground_truth(pose(k), cars(k)):
        factor = 1.0 + rng.normal(0.0, 0.02)
        out.append(d.with_(location=tuple(factor * v for v in d.location), score=0.9))
    return out


def _row(session_id: str, k: int, T: np.ndarray) -> FrameRecord:
    return FrameRecord(session_id, k, 0.1 * k, T.ravel().tolist(), None, None, [],
                       "precomputed", None, f"h{k}", 0.0)  # fmt: skip


def written(store: Store, session_id: str, version: int) -> int:
    """Bytes of landmark parts and observation runs the commit of ``version`` wrote."""
    total = 0
    with store.engine.connect() as conn:
        for table, column in ((map_landmarks, map_landmarks.c.state),
                              (map_observations, map_observations.c.rows)):  # fmt: skip
            total += conn.execute(
                select(func.coalesce(func.sum(func.length(column)), 0)).where(
                    table.c.session_id == session_id, table.c.version == version
                )
            ).scalar()
    return int(total)


def drive_arguments(description: str, frames: int, at: str, window: int, config: str = "{}"):
    """(args, map options, their MapConfig, the window ends) of a bench over this drive:
    ``--frames``, ``--at`` (frames that end a window), ``--window`` and ``--config`` (map
    options as JSON; a bad one exits 2 naming it)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--frames", type=int, default=frames)
    p.add_argument("--at", default=at, help="frames that end a window")
    p.add_argument("--window", type=int, default=window, help="frames averaged per window")
    p.add_argument("--config", default=config, help="MapConfig fields (JSON) over the defaults")
    args = p.parse_args()
    try:
        options = json.loads(args.config)
        map_config = MapConfig.from_dict(options)
    except (ValueError, TypeError, AttributeError) as exc:
        p.error(f"--config: {exc}")
    ends = sorted(int(v) for v in args.at.split(",") if 0 < int(v) <= args.frames)
    return args, options, map_config, ends


def main() -> None:
    args, _, config, ends = drive_arguments(__doc__.split("\n")[0], 3000, "100,300,1000,3000", 50)
    rng = np.random.default_rng(0)
    m = LandmarkMap(CAMERA, config)
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(Path(tmp), fsync=False)
        initial = m.take_delta(full=True)
        version = {}
        for sid in ("runs", "whole"):
            store.create_session(sid, "t", sid, "stream", "open", CAMERA.as_dict(), {}, initial)
            version[sid] = store.session_version(sid)
        sums: dict[str, float] = {}
        print(f"{args.frames} frames; windows of {args.window} frames; SQLite, fsync off; "
              f"map config {args.config}\n")  # fmt: skip
        print("| frames | lead car's observations | map CPU ms/frame | runs: store CPU ms "
              "| runs: KB written | whole: store CPU ms | whole: KB written | whole / runs "
              "CPU | whole / runs KB |")  # fmt: skip
        print("|" + " ---: |" * 9)
        for k in range(args.frames):
            T = pose(k)
            dets = detections(k, rng)
            t0 = time.process_time()
            m.add_frame(k, T, dets)
            m.labels_for_frame(k)
            touched = sorted(m.state.changes.landmarks)
            t1 = time.process_time()
            delta = m.take_delta()
            version["runs"] = store.commit_frames("runs", version["runs"], [_row("runs", k, T)],
                                                  delta)  # fmt: skip
            t2 = time.process_time()
            # Before: the delta held each touched landmark's complete record.
            lms = [m.state.landmarks[i] for i in touched]
            whole = dataclasses.replace(delta, landmarks=tuple(LandmarkPart.of(lm) for lm in lms))
            _ = [encode_state(to_record(lm)) for lm in lms]  # as the store encoded them
            version["whole"] = store.commit_frames("whole", version["whole"],
                                                   [_row("whole", k, T)], whole)  # fmt: skip
            t3 = time.process_time()
            sample = {
                "map": t1 - t0,
                "runs_cpu": t2 - t1,
                "whole_cpu": t3 - t2,
                "runs_bytes": written(store, "runs", version["runs"]),
                "whole_bytes": written(store, "whole", version["whole"]),
            }
            if ends and k + 1 > ends[0] - args.window:
                for key, value in sample.items():
                    sums[key] = sums.get(key, 0.0) + value
            if ends and k + 1 == ends[0]:
                a = {key: v / min(args.window, k + 1) for key, v in sums.items()}
                lead = max(lm.n_obs for lm in m.state.landmarks.values())
                print(f"| {k + 1} | {lead} | {1e3 * a['map']:.2f} | {1e3 * a['runs_cpu']:.2f} | "
                      f"{a['runs_bytes'] / 1e3:.1f} | {1e3 * a['whole_cpu']:.2f} | "
                      f"{a['whole_bytes'] / 1e3:.1f} | {a['whole_cpu'] / a['runs_cpu']:.1f}× | "
                      f"{a['whole_bytes'] / a['runs_bytes']:.1f}× |", flush=True)  # fmt: skip
                sums = {}
                ends.pop(0)
        store.close()


if __name__ == "__main__":
    main()
