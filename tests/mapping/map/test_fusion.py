"""Fusion: chordal mean vs scipy, weighted median, flip resolution, robust position, motion."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapping.geometry.transforms import rot_y, wrap_angle, yaw_from_rotation
from mapping.map import fusion, motion


def test_chordal_mean_matches_scipy(rng):
    base = Rotation.from_euler("xyz", [0.2, -0.4, 1.1])
    R = (base * Rotation.from_rotvec(rng.normal(0, 0.2, (20, 3)))).as_matrix()
    w = rng.uniform(0.1, 2.0, 20)
    ours = fusion.chordal_mean(R, w)
    ref = Rotation.from_matrix(R).mean(weights=w).as_matrix()
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    np.testing.assert_allclose(ours @ ours.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(ours) == pytest.approx(1.0)


@pytest.mark.parametrize("bad", [np.array([1.0, -0.1]), np.array([0.0, 0.0]), np.array([1.0])])
def test_chordal_mean_rejects_bad_weights(bad):
    with pytest.raises(ValueError):
        fusion.chordal_mean(np.stack([np.eye(3), np.eye(3)]), bad)


def test_chordal_mean_rejects_empty():
    with pytest.raises(ValueError, match="N ≥ 1"):
        fusion.chordal_mean(np.zeros((0, 3, 3)))


def test_yaw_of_mean_beyond_90_degrees():
    # Headings around 170° straddle the ±180° seam; the mean must stay near 170°, not 0°.
    yaws = np.radians([165.0, 175.0, -178.0, 170.0])
    R = fusion.chordal_mean(rot_y(yaws))
    assert np.degrees(wrap_angle(yaw_from_rotation(R) - np.radians(173.0))) == pytest.approx(
        0.0, abs=1.0
    )


def test_weighted_median():
    values = np.array([[1.0, 10.0], [2.0, 20.0], [100.0, 30.0]])
    np.testing.assert_allclose(fusion.weighted_median(values, np.ones(3)), [2.0, 20.0])
    np.testing.assert_allclose(fusion.weighted_median(values, np.array([0, 0, 1.0])), [100, 30])


def test_flip_resolution_keeps_heading_not_sideways(rng):
    true = np.radians(120.0)
    yaws = true + rng.normal(0, 0.05, 12)
    yaws[[2, 7, 9]] += np.pi  # the 180° front/back confusion
    R = rot_y(yaws)
    fixed, flipped, inliers = fusion.resolve_heading_flips(R, np.ones(12))
    assert flipped.tolist() == [i in (2, 7, 9) for i in range(12)]
    assert inliers.all()
    mean_yaw = yaw_from_rotation(fusion.chordal_mean(fixed))
    assert abs(wrap_angle(mean_yaw - true)) < np.radians(3.0)
    # Without resolution the three flipped views drag the sum towards zero length: the
    # plain mean's heading is still ~true here, but its weight collapses (|Σ R| shrinks).
    assert np.linalg.norm(R.sum(0)[:, 0]) < np.linalg.norm(fixed.sum(0)[:, 0]) * 0.6


def test_flip_resolution_rejects_sideways_outlier():
    yaws = np.radians([30.0, 32.0, 28.0, 31.0, 120.0])
    _, _, inliers = fusion.resolve_heading_flips(rot_y(yaws), np.ones(5))
    assert inliers.tolist() == [True, True, True, True, False]


def _info(points, cams, sa, sp):
    rays = points - cams
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return fusion.information_matrices(rays, np.full(len(points), sa), np.full(len(points), sp),
                                       np.ones(len(points)))  # fmt: skip


def test_fuse_position_triangulates_along_rays_and_rejects_outliers(rng):
    # A car at (5, 0, 30) seen from cameras driving along z; depth errors along the rays.
    target = np.array([5.0, 0.0, 30.0])
    cams = np.stack([np.zeros(30), np.zeros(30), np.linspace(0, 25, 30)], axis=1)
    rays = target - cams
    scale = 1.0 + rng.normal(0, 0.05, 30)
    scale[4] = 1.6  # gross depth outlier
    points = cams + rays * scale[:, None]
    info = _info(points, cams, 1.0, 0.1)
    p, inliers, _ = fusion.fuse_position(points, info, info, reject=3.0)
    assert not inliers[4]
    assert np.linalg.norm(p - target) < 0.35
    # The plain mean is pulled by the outlier.
    assert np.linalg.norm(points.mean(0) - target) > np.linalg.norm(p - target)


def test_motion_test_static_vs_moving(rng):
    t = np.arange(20.0)
    cams = np.stack([np.zeros(20), np.zeros(20), 1.0 * t], axis=1)  # ego 1 m/frame
    static = np.array([3.0, 0.0, 40.0]) + rng.normal(0, 0.3, (20, 3))
    moving = np.array([3.0, 0.0, 40.0]) + np.outer(t, [0.0, 0.0, 0.8]) + rng.normal(0, 0.3, (20, 3))
    for points, expected in ((static, False), (moving, True)):
        info = _info(points, cams, 1.0, 0.3)
        fit = motion.fit_constant_velocity(points, t, info)
        assert fit is not None
        assert motion.motion_test(fit, 19.0, 19.0, 1.5, 0.15) is expected
    fit = motion.fit_constant_velocity(moving, t, _info(moving, cams, 1.0, 0.3))
    np.testing.assert_allclose(fit.velocity, [0, 0, 0.8], atol=0.1)
    np.testing.assert_allclose(fit.at(10.0), [3.0, 0.0, 48.0], atol=0.5)


def test_motion_test_tolerates_depth_scale_bias():
    # A detector 10 % short on a parked car: apparent drift along with the ego motion.
    t = np.arange(30.0)
    cams = np.stack([np.zeros(30), np.zeros(30), 1.0 * t], axis=1)
    target = np.array([4.0, 0.0, 45.0])
    points = cams + (target - cams) * 0.9
    fit = motion.fit_constant_velocity(points, t, _info(points, cams, 1.0, 0.3))
    assert not motion.motion_test(fit, 29.0, 29.0, 1.5, 0.15)


def test_fit_needs_three_observations():
    pts = np.zeros((2, 3))
    assert (
        motion.fit_constant_velocity(pts, np.array([0.0, 1.0]), np.stack([np.eye(3)] * 2)) is None
    )


@pytest.mark.parametrize("weighting", ["score", "sigma"])
def test_cached_weights_equal_recomputed_ones(weighting):
    from mapping.landmark_map import fusion_settings
    from mapping.map.config import FusionOptions, MapConfig
    from mapping.map.landmark import Landmark
    from mapping.map.observations import N_COLUMNS, OBS, weights

    rng = np.random.default_rng(0)
    config = fusion_settings(MapConfig(fusion=FusionOptions(weighting=weighting))).noise

    def row(frame):
        r = np.zeros(N_COLUMNS)
        r[OBS["frame"]], r[OBS["score"]], r[OBS["depth"]] = frame, rng.uniform(0.3, 1), 20
        r[OBS["sigma_depth"]] = rng.uniform(0.2, 2) if frame % 2 else np.nan
        r[OBS["sigma_alpha"]] = np.nan if frame % 3 else rng.uniform(0.05, 0.5)
        r[OBS["loc"]], r[OBS["cam"]] = rng.normal(0, 5, 3), rng.normal(0, 1, 3)
        r[OBS["R"]], r[OBS["dims"]] = rot_y(rng.uniform(-3, 3)).ravel(), [1.5, 1.6, 3.9]
        return r

    a, b = Landmark(0), Landmark(1)
    for k in range(6):
        a.add(row(k), None, 8)
        if k % 2:
            a.cached_weights(config)  # grows the cache in steps
        b.add(row(10 + k), None, 8)
    mask = np.arange(6) % 2 == 0
    for got, want in zip(a.cached_weights(config, mask), weights(a.obs[mask], config),
                         strict=True):  # fmt: skip
        np.testing.assert_array_equal(got, want)
    a.remove_frame(3)
    a.absorb(b, 8)  # rows removed and reordered: the cache is rebuilt
    for got, want in zip(a.cached_weights(config), weights(a.obs, config), strict=True):
        np.testing.assert_array_equal(got, want)
    other = fusion_settings(
        MapConfig(fusion=FusionOptions(weighting=weighting, depth_sigma_rel=0.2))
    ).noise  # recomputed
    for got, want in zip(a.cached_weights(other), weights(a.obs, other), strict=True):
        np.testing.assert_array_equal(got, want)


def test_heading_from_motion_follows_precise_travel():
    R = rot_y(np.array([0.4]))[0]  # heading off the travel by ~0.4 rad
    v = np.array([0.0, 0.05, 1.0])  # travel along +z (ry = −π/2), a little vertical noise
    turned, how = motion.heading_from_motion(R, v, np.array([0.02, 0.02, 0.05]), np.radians(10))
    assert how == "track"
    assert yaw_from_rotation(turned) == pytest.approx(-np.pi / 2, abs=1e-9)
    np.testing.assert_allclose(turned[:, 1], R[:, 1])  # the vertical axis stays
    np.testing.assert_allclose(turned.T @ turned, np.eye(3), atol=1e-12)
    assert np.linalg.det(turned) == pytest.approx(1.0)


def test_heading_from_motion_only_flips_on_imprecise_but_significant_travel():
    backwards = rot_y(np.array([np.pi / 2]))[0]  # faces −z while the car travels +z
    v, vague = np.array([0.0, 0.0, 1.0]), np.array([0.3, 0.0, 0.3])  # direction ±17°, z 3.3
    turned, how = motion.heading_from_motion(backwards, v, vague, np.radians(10))
    assert how == "flipped"
    assert wrap_angle(yaw_from_rotation(turned) + np.pi / 2) == pytest.approx(0.0, abs=1e-9)
    same, how = motion.heading_from_motion(backwards, v, np.array([0.3, 0.0, 0.8]), np.radians(10))
    assert how == "kept" and same is backwards  # 1.25 σ: not significant


def test_depth_scale_from_parallax_measures_a_biased_detector(rng):
    """Detections s× too far from each camera: the camera's own travel gives s back."""
    cams = np.stack([np.zeros(20), np.zeros(20), np.arange(20.0)], axis=1)  # 1 m per frame
    tracks = []
    for x in (-5.0, 4.0, -3.0, 6.0, 3.5):
        X = np.array([x, 1.6, 40.0])
        points = cams + 1.07 * (X - cams)
        points[:, 2] += rng.normal(0.0, 0.3, 20)  # depth noise, far larger than the lateral
        points[:, 0] += rng.normal(0.0, 0.05, 20)
        tracks.append((cams, points))
    s, n = motion.depth_scale_from_parallax(tracks, min_travel=2.0)
    assert n == 5 and s == pytest.approx(1.07, abs=0.02)
    # A landmark seen without travel tells nothing; none at all gives the identity.
    still = np.zeros((6, 3))
    assert motion.depth_scale_from_parallax([(still, still + np.array([0.0, 0.0, 30.0]))], 2.0) == (
        1.0,
        0,
    )
    assert motion.depth_scale_from_parallax([], 2.0) == (1.0, 0)
