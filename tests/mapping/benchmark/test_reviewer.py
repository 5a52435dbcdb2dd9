"""mapping/benchmark/reviewer.py without a service: the frame count is the metrics' own, the
target's distance, and the reviewer against a fake service that only records."""

from __future__ import annotations

from typing import Any

import numpy as np

from mapping.benchmark.reviewer import Reviewer, Target, count_frame
from mapping.benchmark.reviewer import _Truth as Truth
from mapping.contracts.detections import Detection
from mapping.evaluation import metrics
from mapping.evaluation.kitti_sets import ALL_IN_VIEW


def box(rng, x=None):
    x1 = rng.uniform(0, 1000) if x is None else x
    y1 = rng.uniform(100, 250)
    return (x1, y1, x1 + rng.uniform(10, 200), y1 + rng.uniform(10, 120))


def test_count_frame_is_match_frame(rng):
    difficulty = ALL_IN_VIEW.difficulty
    for _ in range(300):
        gts = [
            Detection(type=str(rng.choice(["Car", "Car", "Van", "DontCare"])), bbox=box(rng),
                      occluded=int(rng.integers(0, 4)), truncated=float(rng.integers(0, 3)),
                      track_id=int(i))
            for i in range(int(rng.integers(0, 6)))
        ]  # fmt: skip
        preds = []
        for _ in range(int(rng.integers(0, 7))):
            if gts and rng.random() < 0.6:  # near a ground-truth box
                g = gts[int(rng.integers(len(gts)))].bbox
                b = tuple(v + rng.normal(0, 6) for v in g)
                b = (min(b[0], b[2] - 1), min(b[1], b[3] - 1), b[2], b[3])
            else:
                b = box(rng)
            preds.append(Detection(type="Car", bbox=b, score=float(rng.choice([0.5, 0.9, 1.0]))))
        for iou in (0.5, 0.7):
            want = metrics.match_frame(preds, gts, iou, difficulty)
            boxes = np.array([p.bbox for p in preds]).reshape(-1, 4)
            scores = np.array([p.score for p in preds], dtype=float)
            tp, fp, outcome = count_frame(
                boxes, scores, Truth.of(gts, difficulty), iou, difficulty.min_height
            )
            assert (tp, fp) == (len(want.matches), len(want.false_positives))
            assert sorted(np.flatnonzero(outcome == -1).tolist()) == sorted(want.false_positives)
            assert {i: gts[j].track_id for i, j, _ in want.matches} == {
                i: int(t) for i, t in enumerate(outcome) if t >= 0
            }


def test_the_targets_distance_counts_missing_and_excess_labels():
    target = Target()
    assert target.distance(95, 0, 100) == 0 and target.reached(95, 0, 100)
    assert target.distance(90, 0, 100) == 5
    assert abs(target.distance(99, 3, 100) - (3 - 1)) < 1e-9  # 1 false positive is allowed
    assert not target.reached(99, 3, 100) and target.reached(99, 1, 100)
    assert 5.0 < target.fp_weight < 5.5


class Recorder:
    """A service whose labels are given and never change; it records what it is asked."""

    def __init__(self, frames: dict[int, list[dict[str, Any]]]):
        self.frames, self.calls = frames, []

    def all_labels(self, session_id: str, first: int = 0, last: int | None = None) -> dict:
        last = max(self.frames) if last is None else last
        return {"version": 1, "frames": [{"index": k, "labels": v} for k, v in
                                         self.frames.items() if first <= k <= last]}  # fmt: skip

    def correct(self, session_id: str, op: str, revision: int, reviewer: str, **fields: Any):
        self.calls.append((op, fields))
        return {"revision": revision + 1, "landmark": 10**9 + len(self.calls)}


def test_labels_at_the_target_ask_for_nothing(kitti_camera):
    gt = {k: [Detection(type="Car", bbox=(100.0 + k, 150, 200 + k, 220), track_id=1,
                        location=(-5.0, 1.6, 12.0), dims=(1.5, 1.6, 3.9))]
          for k in range(5)}  # fmt: skip
    labels = {k: [{"track_id": 7, "bbox": list(v[0].bbox), "score": 0.9, "origin": "machine",
                   "location": [-5.0, 1.6, 12.0], "rotation_y": 0.0, "dims": [1.5, 1.6, 3.9],
                   "extra": {"status": "static"}}] for k, v in gt.items()}  # fmt: skip
    service = Recorder(labels)
    poses = np.tile(np.eye(4), (5, 1, 1))
    outcome = Reviewer(service, "s", kitti_camera, poses, gt).run()
    assert outcome.reached and outcome.stopped == "target" and service.calls == []
    assert outcome.start == outcome.end == (5, 0, 5)
