"""The road heading prior for parked cars: its geometry, its calibration, and its labels; and
the confirmation of parked cars that line up with the road (``labels.road_confirm_score``)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from mapping.contracts.detections import UNKNOWN_ALPHA
from mapping.labels.confirmation import confirmed_by_road, road_confirmable
from mapping.labels.road_heading import (
    RoadHeadings,
    fit_alignment,
    front_back_share,
    nearest_view,
    snap_to_road,
    travel_around,
)
from mapping.landmark_map import LandmarkMap, fusion_settings
from mapping.map.config import CalibrationOptions, LabelOptions, MapConfig
from mapping.map.landmark import Landmark
from mapping.map.observations import OBS
from mapping.map.state import FrameLog, FrameRecord, FrameUpdate
from tests.mapping.drives import ego_pose, observe

ROAD = -math.pi / 2  # the yaw of travel along world +z (ego_pose)


@pytest.mark.parametrize(
    ("yaw", "snapped", "deviation"),
    [
        (ROAD + 0.05, ROAD, 0.05),  # along the road
        (ROAD + math.pi - 0.1, ROAD + math.pi, 0.1),  # against it: the end stays the detector's
        (ROAD + math.pi / 2 + 0.2, ROAD + math.pi / 2, 0.2),  # across, in a bay
        (ROAD - math.pi / 2 - 0.3, ROAD - math.pi / 2, 0.3),  # across the other way
        (ROAD + math.pi / 4, None, math.pi / 4),  # angled at 45°: as far as it gets
    ],
)
def test_a_heading_snaps_to_the_nearest_road_direction(yaw, snapped, deviation):
    got, dev = snap_to_road(yaw, ROAD)
    assert dev == pytest.approx(deviation, abs=1e-9)
    if snapped is not None:
        assert math.cos(got - snapped) == pytest.approx(1.0)


def test_the_mixture_separates_aligned_cars_from_angled_ones(rng):
    aligned = np.abs(rng.normal(0.0, math.radians(3.0), 80))
    angled = np.radians(rng.uniform(30.0, 45.0, 20))
    sigma, share, post = fit_alignment(np.concatenate([aligned, angled]))
    assert math.degrees(sigma) == pytest.approx(3.0, rel=0.25)
    assert share == pytest.approx(0.8, abs=0.05)
    assert np.all(post[:80][aligned < math.radians(6)] > 0.8)  # within 2σ
    assert np.all(post[80:] < 0.01)


def test_the_mixture_widens_with_the_detector_errors(rng):
    """A detector with larger per-car heading errors widens the aligned part: the calibration
    comes from the drive, not from a fixed tolerance."""
    narrow = fit_alignment(np.abs(rng.normal(0.0, math.radians(2.0), 60)))[0]
    wide = fit_alignment(np.abs(rng.normal(0.0, math.radians(8.0), 60)))[0]
    assert math.degrees(narrow) < 3.0 < 6.0 < math.degrees(wide)


def _frames(positions) -> FrameLog:
    log = FrameLog()
    for k, p in enumerate(positions):
        T = np.eye(4)
        T[:3, 3] = p
        log.put(k, FrameRecord(T, "", FrameUpdate(k, 0)))
    return log


def _landmark_seen_nearest_at(frame: int) -> Landmark:
    lm = Landmark(0)
    rows = np.zeros((3, lm.obs.shape[1]))
    rows[:, OBS["frame"]] = [frame - 2, frame, frame + 2]
    rows[:, OBS["depth"]] = [9.0, 4.0, 6.0]  # nearest at ``frame``
    lm.obs = rows
    return lm


def test_travel_is_the_cameras_near_the_nearest_view():
    # The camera drives along +z, then turns to +x from frame 30 on.
    pos = [(0.0, 0.0, float(k)) for k in range(30)] + [(k - 29.0, 0.0, 29.0) for k in range(30, 60)]
    frames = _frames(pos)
    assert travel_around(nearest_view(_landmark_seen_nearest_at(12)), frames) == pytest.approx(ROAD)
    assert travel_around(nearest_view(_landmark_seen_nearest_at(50)), frames) == pytest.approx(0.0)
    standing = _frames([(0.0, 0.0, 0.01 * k) for k in range(40)])
    assert travel_around(nearest_view(_landmark_seen_nearest_at(20)), standing) is None


# Parked cars both sides of a straight road (track, location, world yaw): six line up with it
# (along, against, across), read by the detector a few degrees off each its own way; two are
# parked at an angle (45° and 40° off the road).
PARKED = [
    (1, np.array([-4.0, 1.6, 22.0]), ROAD),
    (2, np.array([4.0, 1.6, 28.0]), ROAD + math.pi),
    (3, np.array([-4.5, 1.6, 34.0]), ROAD),
    (4, np.array([5.0, 1.6, 40.0]), ROAD + math.pi / 2),
    (5, np.array([-4.0, 1.6, 46.0]), ROAD),
    (6, np.array([4.5, 1.6, 52.0]), ROAD + math.pi),
    (7, np.array([-5.0, 1.6, 58.0]), ROAD + math.radians(45)),
    (8, np.array([5.0, 1.6, 64.0]), ROAD - math.radians(40)),
]
READ_OFF = {1: 3.0, 2: -2.0, 3: 1.5, 4: -3.5, 5: 2.5, 6: -1.0, 7: 2.0, 8: -2.0}  # degrees


def _parked_map(camera, prior: bool) -> LandmarkMap:
    m = LandmarkMap(camera, MapConfig(calibration=CalibrationOptions(road_heading_prior=prior)))
    for k in range(45):
        dets = observe(camera, ego_pose(k), PARKED, yaw_offset=lambda t: math.radians(READ_OFF[t]))
        m.add_frame(k, ego_pose(k), dets)
    return m


def test_parked_cars_that_line_up_head_along_the_road(kitti_camera):
    m = _parked_map(kitti_camera, prior=True)
    fit = m.road_headings()
    assert fit.count == 8 and len(fit.rotations) == 6
    assert 1.0 < fit.sigma_deg < 5.0
    truth = {lid: yaw for (lid, _, yaw) in PARKED}
    seen = set()
    for k in (0, 10, 20):
        for lab in m.labels_for_frame(k):
            track = _track_of(m, lab.track_id)
            seen.add(track)
            if track in (7, 8):  # angled: the detector's own reading, not vouched for
                assert lab.alpha == UNKNOWN_ALPHA
                assert abs(math.degrees(lab.rotation_y - truth[track])) == pytest.approx(
                    abs(READ_OFF[track]), abs=0.5
                )
            else:  # the road's direction, exactly (the camera frame is the world's here)
                assert lab.alpha != UNKNOWN_ALPHA and lab.extra["heading_vouched"]
                assert math.cos(lab.rotation_y - truth[track]) == pytest.approx(1.0, abs=1e-9)
    assert seen == set(truth)


def test_a_car_whose_views_disagree_on_its_front_is_not_vouched_for(kitti_camera):
    # Track 3 lines up with the road, but the detector reads it back to front in every third
    # frame: the road gives its axis, not which end is its front.
    m = LandmarkMap(
        kitti_camera, MapConfig(calibration=CalibrationOptions(road_heading_prior=True))
    )
    for k in range(45):

        def off(t, k=k):
            flip = math.pi if t == 3 and k % 3 == 0 else 0.0
            return math.radians(READ_OFF[t]) + flip

        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), PARKED, yaw_offset=off))
    fit = m.road_headings()
    assert fit.count == 8 and len(fit.rotations) == 5
    assert {_track_of(m, lid) for lid in fit.rotations} == {1, 2, 4, 5, 6}
    three = next(lm for lm in m.state.landmarks.values() if _track_of(m, lm.id) == 3)
    assert front_back_share(three) == pytest.approx(2 / 3, abs=0.05)
    labels = [lab for k in (0, 10, 20) for lab in m.labels_for_frame(k)]
    assert all(lab.alpha == UNKNOWN_ALPHA for lab in labels if _track_of(m, lab.track_id) == 3)


def test_without_the_prior_no_parked_heading_is_vouched_for(kitti_camera):
    m = _parked_map(kitti_camera, prior=False)
    assert m.road_headings().rotations == {}
    labels = [lab for k in (0, 10, 20) for lab in m.labels_for_frame(k)]
    assert labels and all(lab.alpha == UNKNOWN_ALPHA for lab in labels)


def test_too_few_parked_cars_calibrate_nothing(kitti_camera):
    m = LandmarkMap(
        kitti_camera,
        MapConfig(
            calibration=CalibrationOptions(road_heading_prior=True, road_heading_landmarks=9)
        ),
    )
    for k in range(45):
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), PARKED))
    fit = m.road_headings()
    assert fit.count == 8 and fit.rotations == {} and math.isnan(fit.sigma_deg)


def _track_of(m: LandmarkMap, landmark_id: int) -> int:
    """The PARKED track a landmark stands for (the nearest car to its fused position)."""
    loc = np.array(next(d["location_world"] for d in m.landmarks_json() if d["id"] == landmark_id))
    return min(PARKED, key=lambda c: np.linalg.norm(c[1] - loc))[0]


CONFIDENT = (1, 2)  # the tracks the detector scores 0.9 in _low_scoring_map; the others 0.5


def _low_scoring_map(camera, road_confirm: float | None, **labels) -> LandmarkMap:
    """PARKED, tracks 1 and 2 detected at 0.9, the others at 0.5 (below confirm_score 0.7),
    the score scale off."""
    config = MapConfig(
        labels=LabelOptions(road_confirm_score=road_confirm, **labels),
        calibration=CalibrationOptions(score_scale_landmarks=0),
    )
    m = LandmarkMap(camera, config)
    off = lambda t: math.radians(READ_OFF[t])  # noqa: E731
    for k in range(45):
        dets = [
            *observe(camera, ego_pose(k), [c for c in PARKED if c[0] in CONFIDENT], 0.9, off),
            *observe(camera, ego_pose(k), [c for c in PARKED if c[0] not in CONFIDENT], 0.5, off),
        ]
        m.add_frame(k, ego_pose(k), dets)
    return m


GATE = {"road_confirm_alpha": 0.05, "road_confirm_purity": 0.8}  # the drive's gate


def _labelled(m: LandmarkMap) -> set[int]:
    return {_track_of(m, lab.track_id) for k in (0, 10, 20) for lab in m.labels_for_frame(k)}


def test_parked_cars_that_line_up_with_the_road_are_confirmed_at_the_road_score(kitti_camera):
    # Without road confirmation only the confident cars are labelled.
    assert _labelled(_low_scoring_map(kitti_camera, None, **GATE)) == set(CONFIDENT)
    m = _low_scoring_map(kitti_camera, 0.45, **GATE)
    drive = m._calibration.at(m.revision)
    assert {_track_of(m, lid) for lid in drive.road_aligned} == {1, 2, 3, 4, 5, 6}
    assert dict(drive.road) == {}  # the heading prior itself stays off
    assert _labelled(m) == {1, 2, 3, 4, 5, 6}  # the angled ones (7, 8) stay unconfirmed
    # Above the road score, or where the drive's gate stays shut, nothing more is confirmed.
    assert _labelled(_low_scoring_map(kitti_camera, 0.55, **GATE)) == set(CONFIDENT)
    shut = _low_scoring_map(kitti_camera, 0.45, road_confirm_alpha=1e-6)
    assert (
        _labelled(shut) == set(CONFIDENT)
        and shut._calibration.at(shut.revision).road_aligned == set()
    )


def _fit(confident: int, low_aligned: int, low_angled: int) -> RoadHeadings:
    """A drive's road calibration (σ 3°, 70 % aligned): ``confident`` aligned landmarks at
    0.9, ``low_aligned`` aligned and ``low_angled`` angled ones at 0.5."""
    n = confident + low_aligned + low_angled
    ids = np.arange(n)
    return RoadHeadings(
        ids, np.zeros(n), np.where(ids < confident + low_aligned, 0.99, 0.01), np.ones(n),
        np.where(ids < confident, 0.9, 0.5), sigma_deg=3.0, aligned_share=0.7, min_posterior=0.8,
    )  # fmt: skip


def test_the_drive_lets_the_road_confirm_only_low_scores_that_line_up_like_its_cars():
    labels = LabelOptions(road_confirm_score=0.45)
    road = _fit(10, 0, 0)
    assert road.clutter_share() == pytest.approx(0.131, abs=0.01)  # random headings that pass
    road = _fit(10, 9, 1)  # low scores that line up like cars: the road vouches
    assert road_confirmable(road, 0.7, 0.45, labels) == road.aligned
    road = _fit(10, 2, 8)  # as often as random headings would: mostly not cars
    assert road_confirmable(road, 0.7, 0.45, labels) == frozenset()
    road = _fit(10, 6, 4)  # beyond clutter, but too few cars among those that line up
    assert road_confirmable(road, 0.7, 0.45, labels) == frozenset()
    assert road_confirmable(road, 0.7, 0.45, replace(labels, road_confirm_purity=0.6))
    road = _fit(0, 9, 1)  # no confident parked car to say how cars line up here
    assert road_confirmable(road, 0.7, 0.45, labels) == frozenset()


def test_road_confirmation_asks_for_the_road_the_score_and_a_parked_landmark(kitti_camera):
    m = _low_scoring_map(kitti_camera, 0.45, **GATE)
    aligned = m._calibration.at(m.revision).road_aligned
    lm = next(lm for lm in m.state.landmarks.values() if lm.id in aligned and lm.best_score < 0.7)
    labels, settings = m.config.labels, fusion_settings(m.config)
    assert confirmed_by_road(lm, 10, 0.45, aligned, labels, settings)
    assert not confirmed_by_road(lm, 10, None, aligned, labels, settings)  # off
    assert not confirmed_by_road(lm, 10, 0.55, aligned, labels, settings)  # none scores that
    assert not confirmed_by_road(lm, 10, 0.45, frozenset(), labels, settings)  # not the road's
    assert not confirmed_by_road(lm, 200, 0.45, aligned, labels, settings)  # no run near it
    # A run needs min_observations views that agree with the fused pose.
    few = LabelOptions(min_observations=lm.n_obs + 1)
    assert not confirmed_by_road(lm, 10, 0.45, aligned, few, settings)
