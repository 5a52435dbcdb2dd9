"""One landmark's fused estimate: mapping.map.estimate.fuse, and what the landmark stores."""

from __future__ import annotations

import numpy as np

from mapping.landmark_map import LandmarkMap, fusion_settings
from mapping.map.config import MapConfig
from mapping.map.estimate import Estimate, fuse
from mapping.map.motion import fit_constant_velocity
from mapping.map.observations import OBS, weights
from tests.mapping.drives import STATIC_CARS, ego_pose, observe


def _landmarks(camera, cars, frames=range(12)) -> LandmarkMap:
    m = LandmarkMap(camera, MapConfig())
    for k in frames:
        m.add_frame(k, ego_pose(k), observe(camera, ego_pose(k), cars))
    return m


def test_the_landmark_stores_what_one_call_of_fuse_gives(kitti_camera):
    m = _landmarks(kitti_camera, STATIC_CARS)
    settings = fusion_settings(m.config)
    for lm in m.state.landmarks.values():
        again = fuse(lm.obs, weights(lm.obs, settings.noise), settings)
        assert isinstance(lm.estimate, Estimate)
        for name in ("location", "R", "dims", "anchor", "velocity"):
            np.testing.assert_array_equal(getattr(lm.estimate, name), getattr(again, name))
        assert (lm.n_inliers, lm.quality, lm.best_score, lm.speed_bound) == (
            again.n_inliers,
            again.quality,
            again.best_score,
            again.speed_bound,
        )
        assert lm.status == again.status == "static" and lm.n_inliers == len(lm.obs)
        truth = next(c[1] for c in STATIC_CARS if np.linalg.norm(c[1] - lm.location) < 0.5)
        np.testing.assert_allclose(lm.location, truth, atol=1e-6)
        np.testing.assert_allclose(lm.velocity, 0.0)


def test_a_moving_car_is_fused_as_moving_along_its_track(kitti_camera):
    # A car ahead driving at 1.5 m/frame while the camera drives at 1: its track says so.
    cars = [(1, np.array([-3.0, 1.6, 20.0]), 0.0)]
    m = LandmarkMap(kitti_camera, MapConfig())
    for k in range(20):
        moved = [(1, cars[0][1] + np.array([0.0, 0.0, 1.5 * k]), 0.0)]
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), moved))
    (lm,) = m.state.landmarks.values()
    settings = fusion_settings(m.config)
    e = fuse(lm.obs, weights(lm.obs, settings.noise), settings)
    assert e.status == "moving" and e.track is not None
    np.testing.assert_allclose(e.velocity, [0.0, 0.0, 1.5], atol=1e-6)
    fit = fit_constant_velocity(lm.obs[:, OBS["loc"]], lm.obs[:, OBS["frame"]],
                                weights(lm.obs, settings.noise).info_unit)  # fmt: skip
    assert fit is not None
    np.testing.assert_allclose(e.anchor, fit.at(19.0), atol=1e-9)  # where it was last seen
