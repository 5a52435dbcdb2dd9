"""Landmark existence from evidence: the calibration alone, then the map that uses it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.labels import existence as ex
from mapping.landmark_map import LandmarkMap
from mapping.map.config import ExistenceOptions, MapConfig
from tests.mapping.drives import STATIC_CARS, ego_pose, observe

CLEAR = int(ex.visibility_bins([10.0], [0.0], [0.0])[0])
HIDDEN = int(ex.visibility_bins([10.0], [0.8], [0.0])[0])


@pytest.mark.parametrize("n", [0, 1, 7])
def test_visibility_bins_shape_and_range(n, rng):
    bins = ex.visibility_bins(rng.uniform(0, 80, n), rng.uniform(0, 1, n), rng.uniform(0, 1, n))
    assert bins.shape == (n,) and bins.dtype == np.int64
    assert np.all((bins >= 0) & (bins < ex.N_BINS))


def test_visibility_bins_refuse_mismatched_lengths():
    with pytest.raises(ValueError, match="equal lengths"):
        ex.visibility_bins([1.0, 2.0], [0.0], [0.0])


def _synthetic(rng, n_real=60, n_clutter=60, p_clear=0.9, p_hidden=0.3, frames=30):
    """Real landmarks seen in clear view and behind others; clutter seen once."""
    evidence, truth = [], []
    for _ in range(n_real):
        bins = np.where(rng.random(frames) < 0.5, CLEAR, HIDDEN)
        p = np.where(bins == CLEAR, p_clear, p_hidden)
        hit = rng.random(frames) < p
        hit[0] = True
        evidence.append(ex.Evidence(
            bins[hit], rng.beta(8 * p[hit], 8 * (1 - p[hit])),
            np.flatnonzero(~hit), bins[~hit], 5000.0,
        ))  # fmt: skip
        truth.append(True)
    for _ in range(n_clutter):
        miss = rng.integers(5, frames)
        evidence.append(ex.Evidence(
            np.array([CLEAR]), rng.beta(2.0, 5.0, 1), np.arange(1, miss + 1),
            np.full(miss, CLEAR), 5000.0,
        ))  # fmt: skip
        truth.append(False)
    return evidence, np.array(truth)


def test_calibration_is_measured_from_the_landmarks_themselves(rng):
    evidence, truth = _synthetic(rng)
    seed = np.array([len(e.hit_bins) >= 5 for e in evidence])
    calibration, existence = ex.fit_calibration(evidence, seed, n_frames=30, image_area=4.6e5)
    # P_D per visibility bin, as simulated (the first hit of each landmark included).
    assert calibration.p_detect[CLEAR] == pytest.approx(0.9, abs=0.08)
    assert calibration.p_detect[HIDDEN] == pytest.approx(0.3, abs=0.08)
    assert np.mean(existence[truth] >= 0.95) >= 0.9
    assert np.all(existence[~truth] < 0.5)


def test_a_miss_behind_a_nearer_landmark_costs_less_than_one_in_clear_view(rng):
    evidence, _ = _synthetic(rng)
    seed = np.array([len(e.hit_bins) >= 5 for e in evidence])
    calibration, _ = ex.fit_calibration(evidence, seed, n_frames=30, image_area=4.6e5)
    hits = ex.Evidence(np.full(6, CLEAR), np.full(6, 0.9), np.zeros(0, np.int64),
                       np.zeros(0, np.int64), 5000.0)  # fmt: skip
    behind = ex.Evidence(hits.hit_bins, hits.hit_scores, np.arange(10, 16), np.full(6, HIDDEN),
                         5000.0)  # fmt: skip
    clear = ex.Evidence(hits.hit_bins, hits.hit_scores, np.arange(10, 16), np.full(6, CLEAR),
                        5000.0)  # fmt: skip
    assert calibration.log_odds(hits) > calibration.log_odds(behind) > calibration.log_odds(clear)
    view = ex.ExistenceView(calibration, {1: 1.0, 2: 1.0}, {1: behind, 2: clear})
    log_behind, n = view.miss_log_probability(1, 10, 15)
    log_clear, _ = view.miss_log_probability(2, 10, 15)
    assert n == 6 and log_behind > log_clear
    assert view.miss_log_probability(1, 0, 9) == (0.0, 0)
    assert view.miss_log_probability(1, 12, 13)[1] == 2


def test_fit_calibration_checks_its_arguments():
    with pytest.raises(ValueError, match="seeds"):
        ex.fit_calibration([ex.Evidence()], np.zeros(2, bool), 1, 1.0)
    calibration, existence = ex.fit_calibration([], np.zeros(0, bool), 1, 1.0)
    assert existence.shape == (0,) and math.isfinite(calibration.prior)


def _existence_map(camera, frames, dropped=()):
    m = LandmarkMap(camera, MapConfig(existence=ExistenceOptions(enabled=True)))
    for k in frames:
        dets = [] if k in dropped else observe(camera, ego_pose(k), STATIC_CARS)
        m.add_frame(k, ego_pose(k), dets)
    return m


def test_existence_labels_bridge_explained_misses_and_survive_a_round_trip(kitti_camera):
    m = _existence_map(kitti_camera, range(20), dropped={9, 10})
    view = m.existence()
    assert set(view.existence) == {lm["id"] for lm in m.landmarks_json()}
    assert all(p >= 0.95 for p in view.existence.values())
    bridged = m.labels_for_frame(9)
    assert {d.track_id for d in bridged} == {d.track_id for d in m.labels_for_frame(8)}
    assert all(d.extra["gap"] >= 1 and 0 < d.score <= 1 for d in bridged)
    # Existence is derived from the stored observations and frames: nothing new to persist.
    copy = LandmarkMap.from_state(m.to_state())
    for k in range(20):
        assert [d.as_dict() for d in copy.labels_for_frame(k)] == [
            d.as_dict() for d in m.labels_for_frame(k)
        ]
