"""The incremental map on synthetic drives with known ground truth."""

from __future__ import annotations

import json
import math
from collections.abc import Container

import numpy as np
import pytest

from mapping.contracts.detections import UNKNOWN_ALPHA, heading_known
from mapping.geometry.boxes import box_corners, clip_boxes, project_boxes
from mapping.geometry.reprojection import truncation
from mapping.geometry.transforms import (
    alpha_from_rotation_y,
    invert_transform,
    make_transform,
    rot_y,
    transform_points,
    wrap_angle,
)
from mapping.landmark_map import LandmarkMap
from mapping.map.config import (
    AssociationOptions,
    CalibrationOptions,
    FusionOptions,
    LabelOptions,
    MapConfig,
    MotionOptions,
)
from mapping.map.landmark_record import decode_array, encode_array
from mapping.map.observations import LEGACY_COLUMNS
from tests.mapping.drives import DIMS, STATIC_CARS, ego_pose, observe, reconfigured, run


def test_static_cars_one_landmark_each_and_exact_labels(kitti_camera):
    m, updates = run(kitti_camera, range(20))
    assert len(m) == 3
    assert m.revision == 20 and m.frame_indices() == list(range(20))
    # Each track always went to the same landmark.
    per_track: dict[int, set[int]] = {}
    for k, u in updates.items():
        for det, lid in zip(observe(kitti_camera, ego_pose(k), STATIC_CARS), u.landmark_ids,
                            strict=True):  # fmt: skip
            per_track.setdefault(det.track_id, set()).add(lid)
    assert all(len(v) == 1 for v in per_track.values())
    labels = m.labels_for_frame(10)
    truth = {d.track_id: d for d in observe(kitti_camera, ego_pose(10), STATIC_CARS)}
    assert len(labels) == len(truth)
    lid_to_track = {next(iter(v)): t for t, v in per_track.items()}
    for lab in labels:
        gt = truth[lid_to_track[lab.track_id]]
        np.testing.assert_allclose(lab.location, gt.location, atol=1e-6)
        np.testing.assert_allclose(lab.bbox, gt.bbox, atol=1e-4)
        assert abs(wrap_angle(lab.rotation_y - gt.rotation_y)) < 1e-6
        assert lab.extra["landmark_id"] == lab.track_id and lab.extra["revision"] == 20
        assert lab.extra["n_obs"] == 20 and 0.0 < lab.score <= 1.0
        assert lab.truncated == pytest.approx(0.0) and lab.occluded in (0, 1, 2)


def test_gap_reassociates_and_labels_missed_frames(kitti_camera):
    # hole_probability=0: ten misses in a row are improbable for a car seen in every other
    # frame (test_long_holes_are_not_bridged); here the bridge itself is under test.
    m = LandmarkMap(
        kitti_camera, MapConfig(labels=LabelOptions(frame_window=15, hole_probability=0.0))
    )
    car = [STATIC_CARS[1]]
    for k in list(range(10)) + list(range(20, 30)):  # missed in frames 10..19
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), car))
    for k in range(10, 20):
        m.add_frame(k, ego_pose(k), [])
    assert len(m) == 1
    labels = m.labels_for_frame(15)
    assert len(labels) == 1  # a label where the detector saw nothing
    truth = observe(kitti_camera, ego_pose(15), car)[0]
    np.testing.assert_allclose(labels[0].location, truth.location, atol=1e-6)
    # Beyond the observed range the motion 18 observations at ~26 m still allow over the
    # ≥ 16 frames to their mean frame is not ruled out (static_drift_*): not at the fused
    # pose, but a few frames along the local fit of the last views, where it still holds.
    for k in range(30, 40):
        m.add_frame(k, ego_pose(k), [])
    (label,) = m.labels_for_frame(31)
    assert label.extra["gap"] == 2
    truth = observe(kitti_camera, ego_pose(31), car)[0]
    np.testing.assert_allclose(label.location, truth.location, atol=1e-6)
    assert not m.labels_for_frame(39)
    off = reconfigured(m, motion={"fit_extrapolation": False})
    assert off.labels_for_frame(29) and not off.labels_for_frame(31)
    # With a looser drift allowance the same landmark extrapolates a few frames, no further.
    m = reconfigured(off, motion={"static_drift_abs": 5.0})
    assert m.labels_for_frame(31) and not m.labels_for_frame(39)


def test_long_holes_are_not_bridged(kitti_camera):
    # Seen in frames 0..9 and 22..29: a car that stood there all along would not have been
    # missed 12 times in a row (bridge_frames), nor 5 times at its detection rate (1 of 1).
    car = [STATIC_CARS[1]]
    m = LandmarkMap(kitti_camera, MapConfig())
    for k in range(30):
        seen = k < 10 or k >= 22
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), car) if seen else [])
    assert len(m) == 1 and m.labels_for_frame(9) and m.labels_for_frame(22)
    assert not m.labels_for_frame(15)
    assert MapConfig().labels.bridge_frames < 12
    m = reconfigured(m, labels={"bridge_frames": 12, "hole_probability": 0.0})
    assert m.labels_for_frame(15)  # the same hole, bridged when both limits allow it
    # A hole of 4 frames is improbable for a landmark seen in 26 of its 30 frames ...
    dense = LandmarkMap(kitti_camera, MapConfig())
    for k in range(30):
        seen = not 12 <= k < 16
        dense.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), car) if seen else [])
    assert (4 / 30) ** 4 < MapConfig().labels.hole_probability and not dense.labels_for_frame(13)
    # ... but frames not added yet are no evidence: streamed without 12, 14 and 15.
    sparse = LandmarkMap(kitti_camera, MapConfig())
    for k in [k for k in range(30) if not 12 <= k < 16]:
        sparse.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), car))
    sparse.add_frame(13, ego_pose(13), [])
    assert 1 / 27 >= MapConfig().labels.hole_probability and len(sparse.labels_for_frame(13)) == 1


def test_confirmation_needs_one_confident_observation(kitti_camera):
    car = [STATIC_CARS[0]]
    m = LandmarkMap(kitti_camera, MapConfig(labels=LabelOptions(confirm_score=0.7)))
    for k in range(8):
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), car, score=0.5))
    assert len(m) == 1 and m.labels_for_frame(5) == []  # eight weak sightings: unconfirmed
    m.add_frame(8, ego_pose(8), observe(kitti_camera, ego_pose(8), car, score=0.75))
    assert len(m.labels_for_frame(5)) == 1  # one confident one confirms the whole landmark
    restored = LandmarkMap.from_state(m.to_state())
    assert restored.labels_for_frame(5) == m.labels_for_frame(5)


def test_parallax_confirms_a_parked_car_seen_weakly_and_not_an_image_fixed_artefact(
    kitti_camera,
):
    # Weak sightings only (0.5 < confirm_score 0.7) while the camera drives 1.5 m a frame.
    car = [(1, np.array([-4.0, 1.6, 30.0]), 0.3)]
    frames = range(16)
    parallax = MapConfig(labels=LabelOptions(parallax_confirmation=True))
    m = LandmarkMap(kitti_camera, parallax)
    for k in frames:
        m.add_frame(k, ego_pose(k, 1.5), observe(kitti_camera, ego_pose(k, 1.5), car, 0.5))
    assert len(m) == 1 and len(m.labels_for_frame(6)) == 1  # its views follow the world
    assert reconfigured(m, labels={"parallax_confirmation": False}).labels_for_frame(6) == []
    assert MapConfig().labels.parallax_confirmation is False  # opt-in
    # The same weak detection at the same place in every image: it drives with the camera.
    m = LandmarkMap(kitti_camera, parallax)
    for k in frames:
        m.add_frame(k, ego_pose(k, 1.5), observe(kitti_camera, ego_pose(0), car, 0.5))
    assert len(m) == 1 and all(m.labels_for_frame(k) == [] for k in frames)


def test_a_confident_run_does_not_confirm_another_run_of_the_landmark(kitti_camera):
    # The camera waits; the same place is detected weakly for 8 frames (a detector's
    # artefact), not at all for longer than frame_window, then confidently for 8 frames.
    car = [STATIC_CARS[0]]
    config = MapConfig(labels=LabelOptions(confirm_score=0.7, frame_window=15))
    m = LandmarkMap(kitti_camera, config)
    for k in [*range(8), *range(30, 38)]:
        score = 0.5 if k < 8 else 0.9
        m.add_frame(k, ego_pose(k, speed=0.0), observe(kitti_camera, ego_pose(0), car, score))
    assert len(m) == 1  # one landmark, seen in two runs
    assert m.labels_for_frame(5) == [] and m.labels_for_frame(7) == []
    assert len(m.labels_for_frame(30)) == len(m.labels_for_frame(34)) == 1
    # Within frame_window, one run: the confident sightings confirm the weak ones.
    near = reconfigured(m, labels={"frame_window": 30})
    assert len(near.labels_for_frame(5)) == 1
    restored = LandmarkMap.from_state(m.to_state())
    assert restored.labels_for_frame(5) == [] and restored.labels_for_frame(34)


def test_observed_frames_need_their_own_box(kitti_camera):
    car = [STATIC_CARS[0]]
    m = LandmarkMap(kitti_camera, MapConfig())
    for k in range(12):
        dets = observe(kitti_camera, ego_pose(k), car)
        if k == 6:  # the right 3D box, but a 2D box shifted by most of its width
            x1, y1, x2, y2 = dets[0].bbox
            shift = 0.7 * (x2 - x1)
            dets = [dets[0].with_(bbox=(x1 + shift, y1, x2 + shift, y2))]
        m.add_frame(k, ego_pose(k), dets)
    assert len(m) == 1 and m.assignments(6) == m.assignments(5)
    assert m.labels_for_frame(5) and m.labels_for_frame(6) == []
    assert len(reconfigured(m, labels={"observed_iou": 0.0}).labels_for_frame(6)) == 1


def test_landmarks_saved_without_boxes_still_load(kitti_camera):
    m, _ = run(kitti_camera, range(12))
    state = m.to_state()
    for lm in state["landmarks"]:  # as written before the bbox columns existed
        obs = decode_array(lm["obs"], "<f8", lm.pop("obs_columns"))
        lm["obs"] = encode_array(obs[:, :LEGACY_COLUMNS], "<f8")
        lm.pop("best_score")
    old = LandmarkMap.from_state(state)
    assert [d.location for d in old.labels_for_frame(8)] == [
        d.location for d in m.labels_for_frame(8)
    ]
    with pytest.raises(ValueError, match="obs_columns"):
        LandmarkMap.from_state(
            {**state, "landmarks": [{**state["landmarks"][0], "obs_columns": 7}]}
        )


def test_single_observations_emit_no_labels(kitti_camera):
    m = LandmarkMap(kitti_camera, MapConfig(labels=LabelOptions(min_observations=3)))
    ghost = observe(kitti_camera, ego_pose(0), [STATIC_CARS[0]], score=0.6)
    m.add_frame(0, ego_pose(0), ghost)
    m.add_frame(1, ego_pose(1), [])
    assert len(m) == 1 and m.labels_for_frame(0) == [] and m.labels_for_frame(1) == []


def test_confident_young_detections_label_their_own_frame(kitti_camera):
    # Below min_observations a landmark is not fused, but a detection scoring at least
    # passthrough_score is kept as the label of its own frame (never of another one).
    m = LandmarkMap(kitti_camera, MapConfig(labels=LabelOptions(min_observations=3)))
    seen = observe(kitti_camera, ego_pose(0), [STATIC_CARS[0]], score=0.9)
    m.add_frame(0, ego_pose(0), seen)
    m.add_frame(1, ego_pose(1), [])
    (label,) = m.labels_for_frame(0)
    np.testing.assert_allclose(label.location, seen[0].location, atol=1e-6)
    np.testing.assert_allclose(label.bbox, seen[0].bbox, atol=1e-4)
    assert m.labels_for_frame(1) == []
    assert reconfigured(m, labels={"passthrough_score": 0.95}).labels_for_frame(0) == []


def test_a_backed_young_detection_labels_its_frame(kitti_camera):
    # With passthrough_backed_score, a less confident detection that a second, agreeing
    # observation backs is a label of its own frame too; alone it is not.
    config = MapConfig(labels=LabelOptions(min_observations=3, passthrough_backed_score=0.7))
    m = LandmarkMap(kitti_camera, config)
    m.add_frame(0, ego_pose(0), observe(kitti_camera, ego_pose(0), [STATIC_CARS[0]], score=0.75))
    assert m.labels_for_frame(0) == []  # one observation: no backing
    m.add_frame(1, ego_pose(1), observe(kitti_camera, ego_pose(1), [STATIC_CARS[0]], score=0.75))
    assert [len(m.labels_for_frame(k)) for k in (0, 1)] == [1, 1]
    assert reconfigured(m, labels={"passthrough_backed_score": None}).labels_for_frame(1) == []
    below = reconfigured(m, labels={"passthrough_backed_score": 0.8})
    assert below.labels_for_frame(1) == []  # below the backed floor


def test_low_scores_and_other_classes_are_rejected(kitti_camera):
    m = LandmarkMap(kitti_camera, MapConfig(association=AssociationOptions(score_threshold=0.5)))
    dets = observe(kitti_camera, ego_pose(0), STATIC_CARS, score=0.4)
    dets.append(dets[0].with_(type="Pedestrian", score=0.9))
    u = m.add_frame(0, ego_pose(0), dets)
    assert u.rejected == len(dets) and u.new == 0 and u.landmark_ids == [None] * len(dets)


def test_detections_behind_the_camera_are_rejected(kitti_camera):
    m = LandmarkMap(kitti_camera, MapConfig())
    dets = observe(kitti_camera, ego_pose(0), STATIC_CARS, score=0.9)
    behind = [d.with_(location=(d.location[0], d.location[1], -d.location[2])) for d in dets]
    u = m.add_frame(0, ego_pose(0), behind + dets[:1])
    assert u.rejected == len(behind) and u.new == 1
    assert u.landmark_ids == [None] * len(behind) + [u.landmark_ids[-1]]


def test_out_of_order_and_idempotent_replacement(kitti_camera):
    order = np.random.default_rng(0).permutation(20).tolist()
    shuffled, _ = run(kitti_camera, order)
    in_order, _ = run(kitti_camera, range(20))
    assert len(shuffled) == len(in_order) == 3
    a = sorted(d.location for d in shuffled.labels_for_frame(7))
    b = sorted(d.location for d in in_order.labels_for_frame(7))
    np.testing.assert_allclose(a, b, atol=1e-6)
    # Identical re-add: nothing changes, revision stays.
    rev = shuffled.revision
    again = shuffled.add_frame(5, ego_pose(5), observe(kitti_camera, ego_pose(5), STATIC_CARS))
    assert not again.changed and shuffled.revision == rev
    # Replacing a frame by an empty one removes its observations.
    n_obs = {d.track_id: d.extra["n_obs"] for d in shuffled.labels_for_frame(5)}
    upd = shuffled.add_frame(5, ego_pose(5), [])
    assert upd.replaced and upd.changed and shuffled.revision == rev + 1
    assert {d.track_id: d.extra["n_obs"] for d in shuffled.labels_for_frame(5)} == {
        k: v - 1 for k, v in n_obs.items()
    }


def test_state_round_trip_behaves_identically(kitti_camera, rng):
    m, _ = run(kitti_camera, range(12))
    state = json.loads(json.dumps(m.to_state()))
    m2 = LandmarkMap.from_state(state)
    assert m2.to_state() == m.to_state()
    for k in range(12, 18):
        dets = observe(kitti_camera, ego_pose(k), STATIC_CARS)
        dets = [d.with_(location=tuple(np.array(d.location) * (1 + rng.normal(0, 0.05))))
                for d in dets]  # fmt: skip
        u1, u2 = m.add_frame(k, ego_pose(k), dets), m2.add_frame(k, ego_pose(k), dets)
        assert u1 == u2
    for k in (3, 15):
        assert [d.as_dict() for d in m.labels_for_frame(k)] == [
            d.as_dict() for d in m2.labels_for_frame(k)
        ]
    with pytest.raises(ValueError, match="format"):
        LandmarkMap.from_state({"format": "other"})


def test_flipped_headings_are_not_averaged_sideways(kitti_camera):
    flips = iter(np.random.default_rng(1).random(200) < 0.25)
    m, _ = run(kitti_camera, range(20), yaw_offset=lambda track: math.pi * next(flips))
    truth = {round(d.location[2]): d for d in observe(kitti_camera, ego_pose(8), STATIC_CARS)}
    for lab in m.labels_for_frame(8):
        gt = min(truth.values(), key=lambda g: abs(g.location[2] - lab.location[2]))
        assert abs(wrap_angle(lab.rotation_y - gt.rotation_y)) < 1e-6


def test_moving_car_is_tracked_not_smeared(kitti_camera):
    def cars(k):  # a parked car and one overtaking us at +0.8 m/frame, heading where it goes
        return [STATIC_CARS[0], (9, np.array([3.5, 1.6, 20.0 + 1.8 * k]), -np.pi / 2)]

    m = LandmarkMap(kitti_camera, MapConfig())
    for k in range(25):
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), cars(k)))
    statuses = sorted(lm["status"] for lm in m.landmarks_json())
    assert statuses == ["moving", "static"]
    labels = {d.extra["status"]: d for d in m.labels_for_frame(12)}
    truth = {d.track_id: d for d in observe(kitti_camera, ego_pose(12), cars(12))}
    np.testing.assert_allclose(labels["moving"].location, truth[9].location, atol=0.05)
    # Not labelled far from its observations (policy "track"), never with "drop".
    dropped = reconfigured(m, motion={"policy": "drop"})
    assert [d.extra["status"] for d in dropped.labels_for_frame(12)] == ["static"]


def _moving_labels(camera, speed, config=None):
    """Labels of frame 12 for a car driving along +z at ``speed`` m/frame that the detector
    always sees facing backwards (yaw_world π/2 instead of −π/2), next to a parked one."""

    def cars(k):
        return [STATIC_CARS[0], (9, np.array([3.5, 1.6, 20.0 + speed * k]), -np.pi / 2)]

    m = LandmarkMap(camera, config or MapConfig())
    for k in range(25):
        m.add_frame(
            k,
            ego_pose(k),
            observe(camera, ego_pose(k), cars(k), yaw_offset=lambda t: np.pi if t == 9 else 0.0),
        )
    truth = {d.track_id: d for d in observe(camera, ego_pose(12), cars(12))}
    return {d.extra["status"]: d for d in m.labels_for_frame(12)}, truth


def test_moving_car_heads_where_it_travels(kitti_camera):
    labels, truth = _moving_labels(kitti_camera, 1.8)
    assert abs(wrap_angle(labels["moving"].rotation_y - truth[9].rotation_y)) < 0.05
    # The parked car keeps its (correct) appearance heading.
    assert abs(wrap_angle(labels["static"].rotation_y - truth[1].rotation_y)) < 1e-6
    # Off: the label keeps the detector's backwards heading.
    off, _ = _moving_labels(kitti_camera, 1.8, MapConfig(motion=MotionOptions(heading=False)))
    assert abs(wrap_angle(off["moving"].rotation_y - truth[9].rotation_y)) > 3.0


def test_only_headings_the_map_can_vouch_for_have_an_alpha(kitti_camera):
    # By default only the direction of travel vouches for a heading: the parked car's label
    # says "unknown" (KITTI's −10) and keeps its estimate in rotation_y.
    labels, truth = _moving_labels(kitti_camera, 1.8)
    moving, static = labels["moving"], labels["static"]
    assert moving.extra["heading_vouched"] and heading_known(moving.alpha)
    loc = moving.location
    assert moving.alpha == pytest.approx(alpha_from_rotation_y(moving.rotation_y, loc[0], loc[2]))
    assert not static.extra["heading_vouched"] and static.alpha == UNKNOWN_ALPHA
    assert abs(wrap_angle(static.rotation_y - truth[1].rotation_y)) < 1e-6
    # With fusion.appearance_heading_views, enough agreeing views vouch for it too.
    views, _ = _moving_labels(
        kitti_camera, 1.8, MapConfig(fusion=FusionOptions(appearance_heading_views=10))
    )
    assert views["static"].extra["heading_vouched"]
    assert views["static"].alpha == pytest.approx(truth[1].alpha, abs=1e-6)
    few, _ = _moving_labels(
        kitti_camera, 1.8, MapConfig(fusion=FusionOptions(appearance_heading_views=100))
    )
    assert few["static"].alpha == UNKNOWN_ALPHA
    # A slow mover's heading is its appearance's too: not vouched for.
    slow, _ = _moving_labels(kitti_camera, 0.25)
    assert slow["moving"].alpha == UNKNOWN_ALPHA


def test_a_long_moving_track_labels_its_first_frames_too(kitti_camera):
    # A car driving 15 m ahead of the camera for 250 frames (250 m): once the drive is in,
    # its landmark's anchor (where it was last seen) is 250 m from where the camera was at
    # the start, beyond the neighbourhood the spatial hash returns. Its first frames still
    # have their label, where it was then; so does the map reloaded from its state. A frame
    # of the start that comes in last (out of order) joins the track, not a new landmark.
    def lead(k):
        return [(9, np.array([0.5, 1.6, 15.0 + k]), -np.pi / 2)]

    m = LandmarkMap(kitti_camera, MapConfig())
    for k in [*range(1, 250), 0]:
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), lead(k)))
    assert [(lm["status"], lm["n_obs"]) for lm in m.landmarks_json()] == [("moving", 250)]
    again = LandmarkMap.from_state(json.loads(json.dumps(m.to_state())))
    for k in (0, 1, 120, 249):
        truth = observe(kitti_camera, ego_pose(k), lead(k))[0]
        for labels in (m.labels_for_frame(k), again.labels_for_frame(k)):
            assert len(labels) == 1, k
            np.testing.assert_allclose(labels[0].location, truth.location, atol=0.05)


def _overtaker_missed(camera, missed: Container[int]) -> LandmarkMap:
    """The map of a car overtaking at 1.8 m/frame, detected in frames 0–29 but not ``missed``."""
    m = LandmarkMap(camera, MapConfig())
    for k in range(30):
        dets = observe(camera, ego_pose(k), [(9, np.array([3.5, 1.6, 20.0 + 1.8 * k]), -np.pi / 2)])
        m.add_frame(k, ego_pose(k), [] if k in missed else dets)
    return m


def test_a_moving_car_is_bridged_while_its_fit_holds(kitti_camera):
    # 10 missed frames: frame 11 lies 2 frames from the nearest detection (beyond
    # motion.max_gap, 1), frames 14 and 15 lie 5 frames from one.
    m = _overtaker_missed(kitti_camera, range(10, 20))
    assert [lm["status"] for lm in m.landmarks_json()] == ["moving"]
    (label,) = m.labels_for_frame(11)  # the exact track's local fit places it there
    truth = observe(kitti_camera, ego_pose(11), [(9, np.array([3.5, 1.6, 39.8]), -np.pi / 2)])
    np.testing.assert_allclose(label.location, truth[0].location, atol=0.05)
    # Five frames out, |σ_v| × 5 exceeds static_drift_abs + static_drift_rel × depth ...
    assert [len(m.labels_for_frame(k)) for k in (14, 15)] == [0, 0]
    # ... unless that allows metres.
    lenient = reconfigured(m, motion={"static_drift_abs": 5.0})
    assert [len(lenient.labels_for_frame(k)) for k in (14, 15)] == [1, 1]
    # Off: only within max_gap of a detection.
    off = reconfigured(m, motion={"fit_bridging": False})
    assert [len(off.labels_for_frame(k)) for k in (10, 11, 18, 19)] == [1, 0, 0, 1]


def test_a_moving_car_is_extrapolated_past_its_track_ends_while_its_fit_holds(kitti_camera):
    # Detected in frames 5–24 only. Past each end its local fit labels the frames where its
    # position uncertainty (|σ_v| × frames out) stays within static_drift_abs +
    # static_drift_rel × depth: two frames before the track, one after it (the fit at the
    # end has fewer views on one side) ...
    m = _overtaker_missed(kitti_camera, {*range(5), *range(25, 30)})
    assert [lm["status"] for lm in m.landmarks_json()] == ["moving"]

    def labelled(m: LandmarkMap) -> list[int]:
        return [k for k in range(30) if m.labels_for_frame(k)]

    assert labelled(m) == list(range(3, 26))
    # ... and with a bound of metres, labels.extrapolate_frames (3) each side, where it was.
    lenient = reconfigured(m, motion={"static_drift_abs": 5.0})
    assert labelled(lenient) == list(range(2, 28))
    for k in (2, 27):
        (label,) = lenient.labels_for_frame(k)
        car = [(9, np.array([3.5, 1.6, 20.0 + 1.8 * k]), -np.pi / 2)]
        np.testing.assert_allclose(
            label.location, observe(kitti_camera, ego_pose(k), car)[0].location, atol=0.05
        )
    one = reconfigured(m, motion={"static_drift_abs": 5.0}, labels={"extrapolate_frames": 1})
    assert labelled(one) == list(range(4, 26))
    assert labelled(reconfigured(m, motion={"fit_extrapolation": False})) == list(range(5, 25))
    fates: dict[int, str] = {}
    m.labels_for_frame(1, fates)
    assert set(fates.values()) == {"motion not ruled out: outside its observed span"}


def test_slow_apparent_motion_does_not_turn_the_heading(kitti_camera):
    # 0.25 m/frame against a 1 m/frame ego motion: below motion.heading_min_ratio (0.3), the
    # drift a depth scale error of a parked car would give; the detected heading stays.
    labels, truth = _moving_labels(kitti_camera, 0.25)
    assert labels["moving"].extra["status"] == "moving"
    assert abs(wrap_angle(labels["moving"].rotation_y - truth[9].rotation_y)) > 3.0


def test_images_feed_bounded_descriptor_banks(kitti_camera):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (375, 1242, 3), dtype=np.uint8)
    m = LandmarkMap(kitti_camera, MapConfig(association=AssociationOptions(max_descriptors=40)))
    for k in range(6):
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), STATIC_CARS), image)
    assert len(m) == 3
    banks = [lm["descriptors"] for lm in m.to_state()["landmarks"]]
    assert all(0 < len(b) <= math.ceil(40 * 32 / 3) * 4 for b in banks)


def test_descriptors_are_compared_only_with_landmarks_within_reach(kitti_camera, monkeypatch):
    """Pairs beyond the rescue reach are infeasible whatever their descriptors, so those
    landmarks' banks are never matched; the map is the same as with every bank matched."""
    import mapping.map.association as assoc

    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (375, 1242, 3), dtype=np.uint8)
    track, loc, yaw = STATIC_CARS[0]
    near, far = [(track, loc, yaw)], [(track + 10, loc + np.array([0.0, 0.0, 30.0]), yaw)]
    frames = [(k, observe(kitti_camera, ego_pose(k), near if k % 2 else far)) for k in range(8)]
    with monkeypatch.context() as everywhere:  # every bank matched, as before the reach test
        everywhere.setattr(LandmarkMap, "descriptor_reach", math.inf)
        full = LandmarkMap(kitti_camera, MapConfig())
        for k, dets in frames:
            full.add_frame(k, ego_pose(k), dets, image)
    banks_seen = []
    original = assoc.descriptor_similarity_matrix
    monkeypatch.setattr(
        assoc,
        "descriptor_similarity_matrix",
        lambda q, b, *a, **kw: banks_seen.append(len(b)) or original(q, b, *a, **kw),
    )
    m = LandmarkMap(kitti_camera, MapConfig())
    for k, dets in frames:
        m.add_frame(k, ego_pose(k), dets, image)
    assert m.to_state() == full.to_state()
    # Two landmarks 30 m apart: each frame's detection reaches only its own.
    assert banks_seen and max(banks_seen) == 1


def test_bad_input_raises_clear_errors(kitti_camera):
    m = LandmarkMap(kitti_camera)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="rigid"):
        m.add_frame(0, bad, [])
    with pytest.raises(ValueError, match="frame index"):
        m.add_frame(-1, np.eye(4), [])
    with pytest.raises(ValueError, match="uint8"):
        m.add_frame(0, np.eye(4), [], image=np.zeros((5, 5, 3), dtype=np.float32))
    with pytest.raises(KeyError, match="not been added"):
        m.labels_for_frame(3)
    with pytest.raises(ValueError, match="weighting"):
        FusionOptions(weighting="median")


def test_config_round_trip():
    c = MapConfig(association=AssociationOptions(score_threshold=0.42, classes=("Car", "Van")))
    assert MapConfig.from_dict(json.loads(json.dumps(c.as_dict()))) == c
    with pytest.raises(ValueError, match="unknown"):
        MapConfig.from_dict({"nope": 1})


def test_world_frame_is_arbitrary(kitti_camera):
    # The same drive expressed in a rotated and shifted world gives the same labels.
    T_new_old = make_transform(rot_y(0.7), np.array([100.0, -2.0, 50.0]))
    a = LandmarkMap(kitti_camera)
    b = LandmarkMap(kitti_camera)
    for k in range(10):
        dets = observe(kitti_camera, ego_pose(k), STATIC_CARS)
        a.add_frame(k, ego_pose(k), dets)
        b.add_frame(k, T_new_old @ ego_pose(k), dets)
    la, lb = a.labels_for_frame(4), b.labels_for_frame(4)
    np.testing.assert_allclose([d.location for d in la], [d.location for d in lb], atol=1e-6)
    assert transform_points(invert_transform(T_new_old), np.zeros(3)).shape == (3,)


@pytest.mark.parametrize("method", ["triangulation", "travel"])
def test_depth_scale_self_calibrates_from_the_poses(kitti_camera, method):
    """A detector that sees every car of this drive 8 % too far (so too small: a smaller box
    of the right size of car): the map measures the factor from the poses, and its labels come
    out at the true distance, with the true box."""

    def biased(T, cars):
        dets = []
        for d in observe(kitti_camera, T, cars):
            loc = 1.08 * np.array(d.location)
            box, _ = project_boxes(kitti_camera, box_corners(DIMS, loc, d.rotation_y)[None])
            dets.append(d.with_(location=tuple(loc), bbox=tuple(box[0])))
        return dets

    cars = [*STATIC_CARS, (4, np.array([5.0, 1.6, 30.0]), 1.0)]
    truth = sorted(observe(kitti_camera, ego_pose(10), cars), key=lambda d: d.location[2])
    # The travel regression is exact; the triangulation fits box centres, which a farther box
    # of the same car moves by a fraction of a pixel.
    tol, px = {"travel": (1e-9, 1e-3), "triangulation": (5e-3, 1.0)}[method]
    for count in (0, 3):
        calibration = CalibrationOptions(depth_scale_landmarks=count, depth_scale_method=method)
        config = MapConfig(calibration=calibration)
        m = LandmarkMap(kitti_camera, config)
        for k in range(20):
            m.add_frame(k, ego_pose(k), biased(ego_pose(k), cars))
        assert m.depth_scale() == pytest.approx(1.08 if count else 1.0, abs=tol)
        labels = m.labels_for_frame(10)  # sorted by depth
        # The scale is a function of the map's state: a reloaded map labels alike.
        again = LandmarkMap.from_state(json.loads(json.dumps(m.to_state())))
        assert again.depth_scale() == m.depth_scale()
        assert [d.location for d in again.labels_for_frame(10)] == [d.location for d in labels]
        assert len(labels) == len(truth)
        for lab, gt in zip(labels, truth, strict=True):
            assert lab.extra["depth_scale"] == m.depth_scale()
            np.testing.assert_allclose(lab.dims, DIMS, rtol=1e-6)
            if count:  # the true position, so the true box
                np.testing.assert_allclose(lab.location, gt.location, rtol=tol, atol=1e-6)
                np.testing.assert_allclose(lab.bbox, gt.bbox, rtol=0, atol=px)
            else:  # the detector's distance (smeared by its apparent motion), a smaller box
                assert lab.location[2] / gt.location[2] > 1.04
                assert lab.bbox[3] - lab.bbox[1] < 0.97 * (gt.bbox[3] - gt.bbox[1])
    with pytest.raises(ValueError, match="depth_scale_landmarks"):
        CalibrationOptions(depth_scale_landmarks=-1)
    with pytest.raises(ValueError, match="depth_scale_method"):
        CalibrationOptions(depth_scale_method="focal")
    with pytest.raises(ValueError, match="depth_scale_sigma"):
        CalibrationOptions(depth_scale_sigma=0.0)


def _truncation(camera, det) -> float:
    corners = box_corners(np.array(det.dims), np.array(det.location), det.rotation_y)[None]
    unclipped, valid = project_boxes(camera, corners, clip=False)
    clipped, _ = clip_boxes(camera, unclipped, valid)
    return float(truncation(clipped, unclipped)[0])


def test_a_parked_car_leaving_the_image_is_labelled_truncated_where_the_detector_lost_it(
    kitti_camera,
):
    """A parked car the camera drives slowly past: the detector finds it while at most 30 %
    of it is cut off by the image border; the map labels it on until it leaves the image,
    with its box clipped to the image and ``truncated`` saying how much is cut off. (Motion
    is ruled out over the whole drive here, so that the border alone decides.)"""
    car = [(1, np.array([-5.0, 1.6, 20.0]), 0.0)]
    config = MapConfig(motion=MotionOptions(static_drift_abs=5.0))
    m = LandmarkMap(kitti_camera, config)
    cut: dict[int, float] = {}
    for k in range(60):
        T = ego_pose(k, speed=0.4)
        found = observe(kitti_camera, T, car)
        cut[k] = _truncation(kitti_camera, found[0]) if found else 1.0
        m.add_frame(k, T, [d for d in found if cut[k] <= 0.3])
    last = max(k for k, t in cut.items() if t <= 0.3)
    beyond = [k for k in range(last + 4, 60) if cut[k] < 0.97]  # past extrapolate_frames
    assert len(beyond) >= 3
    for k in beyond:
        (label,) = m.labels_for_frame(k)
        assert label.truncated == pytest.approx(cut[k], abs=0.05) and label.truncated > 0.3
        x1, y1, x2, y2 = label.bbox
        assert 0 <= x1 < x2 <= kitti_camera.width - 1 and 0 <= y1 < y2 <= kitti_camera.height - 1
    # A car missed in clear view is not labelled past extrapolate_frames: the border, not the
    # detector, must explain the misses.
    clear = LandmarkMap(kitti_camera, config)
    for k in range(60):
        T = ego_pose(k, speed=0.4)
        clear.add_frame(k, T, observe(kitti_camera, T, car) if k <= last - 8 else [])
    assert clear.labels_for_frame(last - 5) and not clear.labels_for_frame(last - 4)
