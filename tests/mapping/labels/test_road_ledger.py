"""The road readings kept as the map changes give exactly the calibration a pass over every
landmark gives, however the map got there: frame by frame, read after every frame, or loaded."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.labels.road_heading import RoadHeadings
from mapping.labels.road_ledger import RoadLedger
from mapping.landmark_map import LandmarkMap
from mapping.map.config import CalibrationOptions, MapConfig
from mapping.map.state import FrameLog, FrameRecord, FrameUpdate
from tests.mapping.drives import ego_pose, observe

ROAD = -math.pi / 2
# Parked cars along, against and across the road, and one at an angle, each read a few degrees
# off; the camera drives past them, so each one's nearest view is among the latest frames for
# a while (its direction of travel is still growing then).
PARKED = [
    (1, np.array([-4.0, 1.6, 14.0]), ROAD),
    (2, np.array([4.0, 1.6, 20.0]), ROAD + math.pi),
    (3, np.array([-4.5, 1.6, 26.0]), ROAD),
    (4, np.array([5.0, 1.6, 32.0]), ROAD + math.pi / 2),
    (5, np.array([-4.0, 1.6, 38.0]), ROAD),
    (6, np.array([5.0, 1.6, 44.0]), ROAD - math.radians(40)),
]
READ_OFF = {1: 3.0, 2: -2.0, 3: 1.5, 4: -3.5, 5: 2.5, 6: -2.0}  # degrees


def _config() -> MapConfig:
    return MapConfig(
        calibration=CalibrationOptions(road_heading_prior=True, road_heading_landmarks=2)
    )


def _fresh(m: LandmarkMap) -> RoadHeadings:
    """The calibration from a ledger that reads every landmark of the map now."""
    c = m.config
    ledger = RoadLedger(m._state.frames, m._state.landmarks, c.labels.min_observations)
    for lid in m._state.landmarks:
        ledger.mark(lid)
    return ledger.headings(
        c.calibration.road_heading_landmarks, c.calibration.road_heading_posterior,
        c.calibration.road_heading_front_back,
    )  # fmt: skip


def _same(a: RoadHeadings, b: RoadHeadings) -> None:
    for name in ("ids", "snapped", "posterior", "front_back", "best_score"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.sigma_deg == b.sigma_deg or (math.isnan(a.sigma_deg) and math.isnan(b.sigma_deg))
    assert dict(a.rotations).keys() == dict(b.rotations).keys()


def _drive(camera, m: LandmarkMap, frames: range, after_each=None) -> None:
    off = lambda t: math.radians(READ_OFF[t])  # noqa: E731
    for k in frames:
        m.add_frame(k, ego_pose(k), observe(camera, ego_pose(k), PARKED, yaw_offset=off))
        if after_each is not None:
            after_each(m)


def test_read_after_every_frame_it_is_the_calibration_of_every_landmark(kitti_camera):
    m = LandmarkMap(kitti_camera, _config())
    counts = []

    def check(m: LandmarkMap) -> None:
        streamed = m.road_headings()
        _same(streamed, _fresh(m))
        counts.append(streamed.count)

    _drive(kitti_camera, m, range(40), check)
    assert counts[-1] == len(PARKED) and max(counts) == len(PARKED)
    assert len(m.road_headings().rotations) == 5  # the angled one keeps its own heading


def test_frames_added_near_a_parked_cars_nearest_view_update_its_direction(kitti_camera):
    """A car's direction of travel comes from the frames around its nearest view: frames
    added there later change it, though the car is not fused again."""
    m = LandmarkMap(kitti_camera, _config())
    _drive(kitti_camera, m, range(12))
    before = m.road_headings()  # read while the nearest cars' travel windows still fill
    for k in range(12, 22):  # the road bends; frames without detections: nothing is re-fused
        T = ego_pose(11).copy()
        T[:3, 3] += [1.5 * (k - 11), 0.0, 0.5 * (k - 11)]
        m.add_frame(k, T, [])
    after = m.road_headings()
    _same(after, _fresh(m))
    assert not np.array_equal(after.snapped, before.snapped)


def test_a_loaded_map_reads_the_road_as_the_map_it_came_from(kitti_camera):
    m = LandmarkMap(kitti_camera, _config())
    _drive(kitti_camera, m, range(40), lambda m: m.road_headings())
    loaded = LandmarkMap.from_state(m.to_state())
    _same(loaded.road_headings(), m.road_headings())
    assert loaded.road_headings().count == len(PARKED)


def test_the_frame_log_hands_its_reader_what_was_put_since_it_last_asked():
    log = FrameLog()
    record = FrameRecord(np.eye(4), "", FrameUpdate(index=0, revision=0))
    log.put(1, record)  # before anyone asked: not kept
    assert log.take_puts() == []
    log.put(5, record)
    log.put(3, record)
    assert log.take_puts() == [5, 3]
    assert log.take_puts() == []
    log.put(7, record)
    log.clear()
    assert log.take_puts() is None
    log.put(2, record)
    assert log.take_puts() == [2]
    for k in range(1100):  # unread for longer than the log is long: read as everything
        log.put(k % 3, record)
    assert log.take_puts() is None


@pytest.mark.parametrize("missing", [5, 17])
def test_membership_in_the_aligned_ids(missing):
    ids = np.array([1, 3, 4, 9, 12])
    road = RoadHeadings(ids, np.zeros(5), np.array([0.9, 0.1, 0.95, 0.99, 0.5]), np.ones(5),
                        np.ones(5), min_posterior=0.8)  # fmt: skip
    assert set(road.aligned) == {1, 4, 9} and road.aligned == frozenset({1, 4, 9})
    assert 4 in road.aligned and 3 not in road.aligned and missing not in road.aligned
    assert set(road.rotations) == {1, 4, 9} and missing not in road.rotations
    assert road.rotations[9].shape == (3, 3)
