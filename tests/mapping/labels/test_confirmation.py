"""Confirmation per run: by score, and by parallax (world-fixed against image-fixed)."""

from __future__ import annotations

import numpy as np

from mapping.geometry.transforms import make_transform
from mapping.labels.confirmation import follows_world, runs
from mapping.map.fusion import information_matrices
from mapping.map.landmark import Landmark
from mapping.map.observations import N_COLUMNS, OBS

Z = 3.0


def poses(frames, speed=1.0):
    """(N, 4, 4): the camera drives along world +z at ``speed`` m/frame."""
    return np.stack([make_transform(np.eye(3), np.array([0.0, 0.0, speed * f])) for f in frames])


def info_of(points, T, along=1.0, perp=0.1):
    rays = points - T[:, :3, 3]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    n = len(points)
    return information_matrices(rays, np.full(n, along), np.full(n, perp), np.ones(n))


def image_fixed(T, in_camera):
    """World positions of a point that stays at ``in_camera`` in the camera's frame."""
    return T[:, :3, 3] + np.einsum("nij,j->ni", T[:, :3, :3], in_camera)


def test_runs_split_at_gaps_longer_than_the_window_in_frame_order():
    lm = Landmark(0)
    for frame, score in [(30, 0.9), (0, 0.5), (31, 0.9), (1, 0.5)]:  # a late frame's rows
        row = np.zeros(N_COLUMNS)
        row[OBS["frame"]], row[OBS["score"]] = frame, score
        lm.add(row, None, 8)
    r = runs(lm, 15)
    assert list(r.best) == [0.5, 0.9] and list(r.frames) == [0, 1, 30, 31]
    assert list(r.near(1)) == [0] and list(r.near(20)) == [1] and list(r.near(60)) == []
    assert list(lm.obs[r.rows_of(1), OBS["frame"]]) == [30, 31]
    assert list(runs(lm, 30).near(1)) == [0] and len(runs(lm, 30).best) == 1  # one run


def test_a_parked_car_follows_the_world_and_an_artefact_the_image():
    rng = np.random.default_rng(0)
    T = poses(range(8))
    car = np.array([3.0, 1.6, 25.0]) + rng.normal(0.0, [0.05, 0.05, 0.3], (8, 3))
    assert follows_world(car, info_of(car, T), T, Z)
    artefact = image_fixed(T, np.array([3.0, 1.6, 20.0])) + rng.normal(0.0, 0.05, (8, 3))
    assert not follows_world(artefact, info_of(artefact, T), T, Z)
    # A camera that waits cannot tell them apart: the run needs a confident detection.
    T_still = poses(range(8), speed=0.0)
    assert not follows_world(car, info_of(car, T_still), T_still, Z)
    assert not follows_world(car[:1], info_of(car[:1], T[:1]), T[:1], Z)


def test_two_image_fixed_artefacts_that_meet_in_the_world_once_do_not_pass():
    # Two image-fixed runs, frames 0-4 and 14-18: the second is seen 10 m nearer, so at
    # frame 14 it stands where the first stood at frame 4. That one pair favours the world
    # strongly (the summed ratio passes); every other pair favours the image.
    frames = [*range(5), *range(14, 19)]
    T = poses(frames)
    points = np.concatenate([
        image_fixed(T[:5], np.array([3.0, 1.6, 30.0])),
        image_fixed(T[5:], np.array([3.0, 1.6, 20.0])),
    ])  # fmt: skip
    assert np.allclose(points[4], points[5])
    assert not follows_world(points, info_of(points, T), T, Z)
    car = np.repeat(points[4][None], len(frames), axis=0)  # a parked car seen in both runs
    assert follows_world(car, info_of(car, T), T, Z)
