"""Association cues (spatial hash, ray-anisotropic gate, ORB, cost, assignment) and purity."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mapping.benchmark.relabel_benchmark import run_sequence
from mapping.benchmark.simulate import HARSH, NamedNoise, NoiseModel
from mapping.evaluation import metrics
from mapping.map import association as assoc
from mapping.map.config import MapConfig


def test_normalised_distance_is_anisotropic():
    det = np.array([[0.0, 0.0, 20.0]])
    cam = np.zeros(3)
    landmarks = np.array([[0.0, 0.0, 24.0], [2.0, 0.0, 20.0]])  # 4 m along the ray, 2 m across
    d = assoc.normalised_distances(det, cam, landmarks, np.array([8.0]), np.array([1.0]))
    np.testing.assert_allclose(d, [[0.5, 2.0]])


def test_costs_gate_and_prefer_the_consistent_pair():
    iou = np.array([[0.8, 0.05], [0.1, 0.6]])
    dist = np.array([[0.2, 0.3], [1.5, 0.4]])
    w = assoc.AssociationWeights()
    cost = assoc.association_costs(iou, dist, None, w)
    assert cost[0, 1] >= 1e6  # IoU below iou_min although inside the 3D gate
    assert cost[1, 0] >= 1e6  # outside the gate and not rescued by IoU
    assert assoc.assign(cost, w.max_cost) == [(0, 0), (1, 1)]
    # No 2D evidence (landmark off-image): the 3D gate alone decides.
    cost = assoc.association_costs(np.full((1, 1), np.nan), np.array([[0.5]]), None, w)
    assert cost[0, 0] == pytest.approx(1.0)


def test_descriptor_rescue_and_penalty():
    w = assoc.AssociationWeights()
    iou = np.array([[0.3, 0.3]])
    dist = np.array([[1.4, 1.4]])  # outside the plain gate, inside twice the gate
    sim = np.array([[0.8, 0.0]])
    cost = assoc.association_costs(iou, dist, sim, w)
    assert cost[0, 0] < 1e6 <= cost[0, 1]


def test_assign_empty():
    assert assoc.assign(np.zeros((0, 3)), 1.0) == []
    assert assoc.assign(np.zeros((2, 0)), 1.0) == []


def _texture(seed: int, size=(200, 300)) -> np.ndarray:
    r = np.random.default_rng(seed)
    img = r.uniform(0, 255, (size[0] // 6, size[1] // 6)).astype(np.float32)
    img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_CUBIC)
    return cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def test_orb_similarity_separates_same_and_different_objects():
    a, b = _texture(1), _texture(2)
    box = (40.0, 30.0, 200.0, 150.0)
    da = assoc.orb_descriptors(a, box)
    assert da.dtype == np.uint8 and da.shape[1] == 32 and 5 <= len(da) <= 32
    shifted = np.roll(a, (3, 5), axis=(0, 1))  # same object, moved a few pixels
    same = assoc.descriptor_similarity(
        assoc.orb_descriptors(shifted, (45.0, 33.0, 205.0, 153.0)), da
    )
    other = assoc.descriptor_similarity(assoc.orb_descriptors(b, box), da)
    assert same > 0.8 and other < 0.2


def test_orb_empty_and_tiny_crops():
    img = np.zeros((50, 50), dtype=np.uint8)
    assert assoc.orb_descriptors(img, (0, 0, 40, 40)).shape == (0, 32)  # featureless
    assert assoc.orb_descriptors(_texture(0), (10, 10, 14, 14)).shape == (0, 32)  # too small
    assert assoc.orb_descriptors(_texture(0), (500, 500, 600, 600)).shape == (0, 32)  # outside
    assert np.isnan(
        assoc.descriptor_similarity(np.zeros((0, 32), np.uint8), np.ones((3, 32), np.uint8))
    )


@pytest.mark.parametrize(
    ("noise", "seeds", "min_purity"),
    [(NoiseModel(), (0, 1, 2), 0.97), (HARSH, (0,), 0.93)],
    ids=["default-noise", "harsh-noise"],
)
def test_association_purity_on_real_sequence_0000(kitti_tracking_dir, noise, seeds, min_purity):
    """Landmarks vs ground-truth tracks on real poses/labels with the simulated detector.

    Purity: each landmark's detections come from one car; completeness (purity with the roles
    swapped): each car's detections went to one landmark (re-association, no duplicates).
    Measured 1.0 / 1.0 for seeds 0–3 at default noise and ≥ 0.97 with HARSH (seed 0–3);
    the thresholds leave margin for other seeds.
    """
    for seed in seeds:
        r = run_sequence(kitti_tracking_dir, "0000", seed, MapConfig(), NamedNoise(noise), 0.7, 0.3)
        pairs = r.observation_pairs
        assert len(pairs) > 100
        purity = metrics.association_purity(pairs)
        completeness = metrics.association_purity([(t, lm) for lm, t in pairs])
        assert purity >= min_purity, (seed, purity)
        assert completeness >= min_purity - 0.02, (seed, completeness)


def test_descriptor_similarity_matrix_equals_pairwise():
    from mapping.map.association import descriptor_similarity, descriptor_similarity_matrix

    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, size=(40, 32), dtype=np.uint8)

    def noisy(rows, flips):
        d = base[rows].copy()
        for r in range(len(d)):
            for _ in range(flips):
                d[r, rng.integers(32)] ^= np.uint8(1 << int(rng.integers(8)))
        return d

    queries = [noisy(rng.choice(40, k, replace=False), 3) for k in (5, 0, 12, 1)]
    banks = [noisy(rng.choice(40, k, replace=False), 6) for k in (20, 1, 0, 33)]
    banks.append(rng.integers(0, 256, size=(7, 32), dtype=np.uint8))
    got = descriptor_similarity_matrix(queries, banks)
    want = np.array([[descriptor_similarity(q, b) for b in banks] for q in queries])
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(got)], want[~np.isnan(want)], rtol=0, atol=1e-12)
    assert np.nanmax(got) > 0.5 and np.nanmin(got) < 0.5  # both regimes exercised
    assert descriptor_similarity_matrix([], banks).shape == (0, 5)
