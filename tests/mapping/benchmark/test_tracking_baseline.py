"""bench/tracking_baseline.py: the plain tracking-by-detection baseline of issue 14 part 5."""

from __future__ import annotations

import numpy as np

from bench.tracking_baseline import Baseline, run
from mapping.benchmark.simulate import NoiseModel, SimulatedDetector
from mapping.geometry.transforms import make_transform
from tests.mapping.benchmark.test_simulate import car


def test_baseline_keeps_one_track_per_parked_car_and_labels_its_span(kitti_camera):
    baseline = Baseline(kitti_camera)
    det = SimulatedDetector(kitti_camera, NoiseModel(fp_rate=0.0), seed=0)
    cars_world = [(-4.0, 40.0), (4.0, 30.0)]
    for k in range(20):
        T = make_transform(np.eye(3), np.array([0.0, 0.0, 0.5 * k]))  # driving along +z
        gts = [car(kitti_camera, t, x, z - 0.5 * k) for t, (x, z) in enumerate(cars_world)]
        baseline.add_frame(k, T, det.detect(gts))
    # One track per car; a detection far off in depth (the simulated tail) starts its own.
    assert sum(len(t.frames) >= baseline.min_hits for t in baseline.tracks) == 2
    labels = baseline.labels_for_frame(10)
    assert len(labels) == 2
    got = sorted(d.location for d in labels)
    np.testing.assert_allclose(got, [(-4.0, 1.65, 35.0), (4.0, 1.65, 25.0)], atol=0.8)


def test_baseline_and_relabel_run_in_one_report(kitti_tracking_dir):
    text = run(kitti_tracking_dir, ["0000"], "default", 0)
    assert "| baseline |" in text and "| relabel |" in text and "CPU time" in text
