"""What the label policy is handed per frame (FrameContext, the drive's Calibrations) and
what it keeps of each landmark's estimate (EstimateCache)."""

from __future__ import annotations

import gc

import numpy as np

from mapping.geometry.transforms import transform_points
from mapping.labels.depth_scale import estimate as depth_scale_estimate
from mapping.labels.drive_calibration import Calibrations
from mapping.labels.estimate_cache import EstimateCache
from mapping.labels.frame_context import FrameContext
from mapping.landmark_map import LandmarkMap, fusion_settings
from mapping.map.config import CalibrationOptions, MapConfig
from tests.mapping.drives import STATIC_CARS, ego_pose, observe


def _map(camera, config: MapConfig | None = None, frames=range(15)) -> LandmarkMap:
    m = LandmarkMap(camera, config or MapConfig())
    for k in frames:
        m.add_frame(k, ego_pose(k), observe(camera, ego_pose(k), STATIC_CARS))
    return m


def test_a_frame_context_holds_the_frame_and_the_drive_at_its_revision(kitti_camera):
    m = _map(kitti_camera)
    drive = m._calibration.at(m.revision)
    assert isinstance(drive, Calibrations)
    assert (drive.depth_scale, drive.existence, dict(drive.road)) == (1.0, None, {})
    assert drive.score_scale == m.score_scale()
    frame = m._labeler.context(7, m.revision, drive)
    assert isinstance(frame, FrameContext) and (frame.index, frame.revision) == (7, m.revision)
    np.testing.assert_array_equal(frame.T_world_cam, ego_pose(7))
    np.testing.assert_allclose(frame.cam_world, transform_points(ego_pose(7), kitti_camera.center))
    assert frame.thresholds.confirm == m.config.labels.confirm_score * drive.score_scale
    # The labels of a frame are the labeler's answer for that context.
    ids = m._index.in_frame(7, frame.T_world_cam, frame.cam_world)
    nearby = [m.state.landmarks[i] for i in ids]
    assert m._labeler.labels(frame, nearby) == m.labels_for_frame(7)


def test_the_cache_keeps_a_value_per_estimate_and_forgets_the_landmark(kitti_camera):
    m = _map(kitti_camera)
    cache, calls = EstimateCache(), []
    lm = next(iter(m.state.landmarks.values()))

    def compute() -> int:
        calls.append(1)
        return len(calls)

    assert cache.get(lm, "k", compute) == cache.get(lm, "k", compute) == 1
    lm.fuse(fusion_settings(m.config))  # a new estimate: computed again
    assert cache.get(lm, "k", compute) == 2
    assert cache.get(lm, "other", compute) == 3
    del lm
    m.state.landmarks.clear()
    gc.collect()
    assert len(cache._entries) == 0  # the landmark gone, its values went with it


def test_the_depth_scale_of_unbiased_detections_is_one(kitti_camera):
    config = MapConfig(calibration=CalibrationOptions(depth_scale_landmarks=2))
    m = _map(kitti_camera, config, range(30))
    cache = EstimateCache()
    scale = depth_scale_estimate(m.state.landmarks.values(), m.state.frames, kitti_camera,
                                 config, fusion_settings(config), cache)  # fmt: skip
    assert abs(scale - 1.0) < 0.02 and scale == m.depth_scale()
