"""mapping.benchmark.bursty_detector: the independent detector does what its docstring says."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.benchmark.bursty_detector import MEAN_DIMS, BurstyDetector, BurstyModel
from mapping.benchmark.decoys import Decoys
from mapping.benchmark.simulate import (
    NOISE_MODELS,
    NamedNoise,
    NoiseModel,
    SimulatedDetector,
    drive_detections,
)

from .test_simulate import car

QUIET = BurstyModel(clutter_rate=0.0, duplicate=0.0)


def test_misses_come_in_runs(kitti_camera):
    """A car of constant visibility is missed after a miss far more often than after a hit:
    P(miss | miss) = stay + (1 − stay)(1 − p), P(miss | hit) = 1 − p."""
    det = BurstyDetector(kitti_camera, QUIET, seed=1)
    g = car(kitti_camera, 0, 2.0, 25.0, occluded=1)
    found = np.array([bool(det.detect([g])) for _ in range(4000)])
    after_miss = ~found[1:][~found[:-1]]
    after_hit = ~found[1:][found[:-1]]
    p = QUIET.p_max * det.visibility(g) ** QUIET.q_power
    assert after_hit.mean() == pytest.approx(1 - p, abs=0.04)
    assert after_miss.mean() == pytest.approx(QUIET.stay + (1 - QUIET.stay) * (1 - p), abs=0.04)
    # mapping.benchmark.simulate's detector misses independently: no such runs.
    sim = SimulatedDetector(kitti_camera, NoiseModel(fp_rate=0.0))
    hits = np.array([bool(sim.detect([g])) for _ in range(4000)])
    assert abs((~hits[1:][~hits[:-1]]).mean() - (~hits[1:][hits[:-1]]).mean()) < 0.05


def test_scores_follow_visibility_and_depth_errors_have_heavy_tails(kitti_camera):
    det = BurstyDetector(kitti_camera, QUIET, seed=2)
    cells = [car(kitti_camera, k, 0.0, 15.0, occluded=o) for k, o in enumerate((0, 1, 2))]
    scores: dict[int, list[float]] = {0: [], 1: [], 2: []}
    rel: list[float] = []
    for _ in range(3000):
        for d in det.detect(cells):
            k = d.extra["gt_track_id"]
            scores[k].append(d.score)
            if k == 0:
                rel.append(np.linalg.norm(d.location) / np.linalg.norm(cells[0].location) - 1)
    means = [float(np.mean(scores[k])) for k in range(3)]
    assert means[0] > 0.85 and 0.55 < means[1] < 0.75 and means[2] < 0.55
    assert len(scores[0]) > len(scores[1]) > len(scores[2])
    x = np.asarray(rel) - np.mean(rel)
    kurtosis = float(np.mean(x**4) / np.mean(x**2) ** 2)
    assert kurtosis > 5.0  # a Gaussian's is 3; Student's t (3 dof) has none finite


def test_sizes_duplicates_and_clutter(kitti_camera):
    model = BurstyModel(duplicate=1.0, clutter_rate=2.0)
    det = BurstyDetector(kitti_camera, model, seed=3)
    g = car(kitti_camera, 7, -3.0, 12.0)
    out = [d for _ in range(200) for d in det.detect([g])]
    real = [d for d in out if d.extra["gt_track_id"] == 7]
    assert real and all(d.sigma_depth is None and d.sigma_alpha is None for d in out)
    np.testing.assert_allclose(np.median([d.dims for d in real], axis=0), MEAN_DIMS, rtol=0.02)
    untracked = [d for d in out if d.extra["gt_track_id"] is None]
    assert len(untracked) > len(real)  # one duplicate per found car, and the clutter
    assert all(0.0 < d.score < 1.0 for d in out)


def test_bad_parameters_and_decoys_are_refused(kitti_camera):
    with pytest.raises(ValueError, match="stay"):
        BurstyModel(stay=1.5)
    with pytest.raises(ValueError, match="far"):
        BurstyModel(far=0.0)
    T = np.repeat(np.eye(4)[None], 3, axis=0)
    with pytest.raises(ValueError, match="decoys"):
        drive_detections(kitti_camera, T, {}, NamedNoise(BurstyModel(), decoys=Decoys()), 0)
    out = drive_detections(kitti_camera, T, {0: [car(kitti_camera, 1, 0.0, 10.0)]},
                           NOISE_MODELS["bursty"], 0)  # fmt: skip
    assert len(out) == 3
