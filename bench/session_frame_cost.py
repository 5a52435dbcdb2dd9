"""What a streamed frame costs a session against the session's length, for a map config.

    python bench/session_frame_cost.py [--frames 300] [--at 100,200,300] [--window 20]
        [--config '{"existence": {"enabled": true}}']

The drive of ``bench/track_length.py`` (a lead car followed, parked cars passed, 2 % depth
noise) goes frame by frame through :class:`service.sessions.SessionService` in this process
(fleet-side detections, SQLite, fsync off: the CPU, not the disk), as ``POST …/frames`` does
behind HTTP. Prints the CPU per frame averaged over the ``--window`` frames ending at each
``--at`` frame, whether the answers carried labels or deferred them (``labels_deferred``: a
map option whose labels re-collect the whole session at every revision), and the CPU of
asking for the last frame's labels once afterwards (``GET …/frames/{k}/labels``).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.track_length import CAMERA, detections, drive_arguments, pose  # noqa: E402
from service.schemas import SessionOptions  # noqa: E402
from service.sessions import FrameInput, SessionService  # noqa: E402
from service.store import Store  # noqa: E402


def main() -> int:
    args, options, _, ends = drive_arguments(
        __doc__.split("\n")[0], 300, "100,200,300", 20, '{"existence": {"enabled": true}}'
    )
    rng = np.random.default_rng(0)
    cpu: list[float] = []
    deferred = set()
    with tempfile.TemporaryDirectory() as tmp:
        service = SessionService(Store(Path(tmp), fsync=False), registry=None)
        sid = service.create(
            "bench", "stream", CAMERA, SessionOptions.model_validate({"map": options})
        ).id
        for k in range(args.frames):
            frame = FrameInput(k, 0.1 * k, pose(k).ravel().tolist(), None, detections(k, rng))
            start = time.process_time()
            result = service.add_frame("bench", sid, frame)
            cpu.append(time.process_time() - start)
            deferred.add(result.labels_deferred)
        start = time.process_time()
        *_, labels = service.labels("bench", sid, args.frames - 1)
        asked = time.process_time() - start
        service.store.close()
    print(f"{args.frames} frames through SessionService (SQLite, fsync off); map options "
          f"{args.config}; labels in the answers: "
          f"{'deferred' if deferred == {True} else 'computed'}\n")  # fmt: skip
    print("| frames | CPU ms/frame |")
    print("| ---: | ---: |")
    for end in ends:
        window = cpu[max(0, end - args.window) : end]
        print(f"| {end} | {1e3 * float(np.mean(window)):.1f} |")
    print(f"\nthe last frame's labels asked for afterwards: {1e3 * asked:.1f} ms of CPU "
          f"({len(labels)} labels)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
