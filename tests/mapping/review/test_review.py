"""Corrections over the machine's labels (mapping.review): each op, undo by leaving it out,
re-attachment after a re-run renumbered the landmarks, and conflicts."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.geometry.boxes import box_from_world
from mapping.geometry.transforms import rot_y
from mapping.landmark_map import LandmarkMap
from mapping.review.cars import interpolate
from mapping.review.corrections import (
    HUMAN_ID_BASE,
    CameraBox,
    Correction,
    CorrectionError,
    WorldBox,
    parse_fields,
)
from mapping.review.review import ATTACHED, REATTACHED, UNATTACHED, Review
from tests.mapping.drives import DIMS, STATIC_CARS, ego_pose, observe, run

FRAMES = range(0, 30)


@pytest.fixture(scope="module")
def drive(kitti_camera):
    m, _ = run(kitti_camera, FRAMES)
    return m


def _correction(seq, op, review=None, seen=0, **fields):
    """A committed correction as the service makes it (anchor from ``review``)."""
    body = parse_fields(op, fields)
    landmark = body.get("landmark")
    if op in ("add", "split"):
        landmark = HUMAN_ID_BASE + seq
    elif op == "merge":
        landmark = body["landmarks"][0]
    anchors = []
    if review is not None and op not in ("add", "mark_reviewed"):
        at = body.get("frame", 10)
        for name in body["landmarks"] if op == "merge" else [body["landmark"]]:
            box = review.box_of(name, at)
            anchors += [] if box is None else [(at, box)]
    return Correction(f"c{seq:06d}", seq, op, body, "ana", seen, committed=100 + seq,
                      landmark=landmark, anchors=tuple(anchors))  # fmt: skip


def _by_id(review, frames=FRAMES):
    out = {}
    for k in frames:
        for d in review.labels(k):
            out.setdefault(d.track_id, {})[k] = d
    return out


def _world(d, k):
    return CameraBox(d.dims, d.location, d.rotation_y).to_world(ego_pose(k))


def test_no_corrections_give_the_machine_labels(drive):
    review = Review(drive, [])
    for k in FRAMES:
        assert review.labels(k) == drive.labels_for_frame(k)


def test_parse_fields_names_the_bad_field():
    with pytest.raises(CorrectionError) as e:
        parse_fields("set_box", {"landmark": 1, "frame": 2, "box": {"dims": [1, 2], "location":
                                 [0, 0, 5], "rotation_y": 0}})  # fmt: skip
    assert e.value.field == "box.dims"
    with pytest.raises(CorrectionError) as e:
        parse_fields("merge", {"landmarks": [3, 3]})
    assert e.value.field == "landmarks"
    with pytest.raises(CorrectionError) as e:
        parse_fields("teleport", {})
    assert e.value.field == "op"
    with pytest.raises(CorrectionError) as e:
        parse_fields("delete", {"landmark": 1, "colour": "red"})
    assert e.value.field == "colour"


def test_set_box_on_a_parked_car_moves_it_in_every_frame(drive):
    base = Review(drive, [])
    labels = _by_id(base)
    lid, seen = max(labels.items(), key=lambda kv: len(kv[1]))
    k = sorted(seen)[len(seen) // 2]
    d = seen[k]
    moved = (d.location[0] + 1.0, d.location[1], d.location[2] + 0.5)
    c = _correction(
        1,
        "set_box",
        base,
        landmark=lid,
        frame=k,
        box={"dims": [1.6, 1.7, 4.2], "location": list(moved), "rotation_y": 0.4},
    )
    after = _by_id(Review(drive, [c]))
    target = CameraBox((1.6, 1.7, 4.2), moved, 0.4).to_world(ego_pose(k))
    assert set(after[lid]) >= set(seen)  # labelled at least where the machine labelled it
    for j, label in after[lid].items():
        assert label.extra["origin"] == "human" and label.extra["corrections"] == ["c000001"]
        w = _world(label, j)
        assert np.allclose(w.location, target.location, atol=1e-6)
        assert np.allclose(w.dims, [1.6, 1.7, 4.2])
    for other, frames in labels.items():  # the other cars are as they were
        if other != lid:
            assert {j: x.location for j, x in after[other].items()} == {
                j: x.location for j, x in frames.items()
            }


def test_delete_removes_a_car_from_every_frame(drive):
    base = Review(drive, [])
    lid = next(iter(_by_id(base)))
    review = Review(drive, [_correction(1, "delete", base, landmark=lid)])
    assert lid not in _by_id(review)
    assert review.attachments["c000001"] == (lid, ATTACHED)


def test_add_labels_a_missed_car_where_it_is_in_view(drive, kitti_camera):
    k = 3
    loc, ry = box_from_world(ego_pose(k), np.array([[3.0, 1.6, 18.0]]), rot_y(np.array([0.0])))
    c = _correction(1, "add", frame=k, box={"dims": DIMS.tolist(), "location": loc[0].tolist(),
                                            "rotation_y": float(ry[0])})  # fmt: skip
    review = Review(drive, [c])
    added = _by_id(review)[HUMAN_ID_BASE + 1]
    assert k in added and all(d.extra["origin"] == "human" for d in added.values())
    assert max(added) < 18  # gone once the camera has passed it
    for j, d in added.items():
        assert np.allclose(_world(d, j).location, [3.0, 1.6, 18.0], atol=1e-6)
    (car,) = [c for c in review.cars_json() if c["id"] == HUMAN_ID_BASE + 1]
    assert car["origin"] == "human" and car["frames"][0] == 0
    assert min(added) >= car["frames"][0] and car["frames"][1] >= max(added) - 1


def test_merge_and_split(drive):
    base = Review(drive, [])
    a, b = sorted(_by_id(base))[:2]
    merged = Review(drive, [_correction(1, "merge", base, landmarks=[a, b])])
    labels = _by_id(merged)
    assert b not in labels and a in labels
    assert merged.resolve(b) == a
    split = _correction(2, "split", merged, landmark=a, frame=12)
    review = Review(drive, [_correction(1, "merge", base, landmarks=[a, b]), split])
    labels = _by_id(review)
    assert all(j < 12 for j in labels[a]) and all(j >= 12 for j in labels[HUMAN_ID_BASE + 2])


def test_moving_car_keyframes_interpolate_in_the_world(kitti_camera):
    m = LandmarkMap(kitti_camera)
    for k in range(30):  # one car driving ahead at 0.5 m/frame beside the road
        car = [(7, np.array([-3.0, 1.6, 12.0 + 1.5 * k]), 0.0)]
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), car))
    base = Review(m, [])
    (lid,) = _by_id(base)
    assert base.cars_json()[0]["motion"] == "moving"

    def key(seq, k, x):
        loc, ry = box_from_world(ego_pose(k), np.array([[x, 1.6, 12.0 + 1.5 * k]]),
                                 rot_y(np.array([0.0])))  # fmt: skip
        return _correction(
            seq,
            "set_box",
            base,
            landmark=lid,
            frame=k,
            box={"dims": DIMS.tolist(), "location": loc[0].tolist(), "rotation_y": float(ry[0])},
        )

    review = Review(m, [key(1, 10, -2.0), key(2, 20, -1.0)])
    labels = _by_id(review)[lid]
    assert labels[10].extra["origin"] == labels[20].extra["origin"] == "human"
    assert labels[15].extra["origin"] == "interpolated"
    assert np.isclose(_world(labels[15], 15).location[0], -1.5, atol=1e-6)
    assert labels[5].extra["origin"] == "machine"  # outside the keyframes: the machine's
    assert np.isclose(_world(labels[5], 5).location[0], -3.0, atol=0.05)


def test_interpolate_turns_the_short_way():
    a = WorldBox(np.zeros(3), rot_y(np.radians(170.0)), DIMS)
    b = WorldBox(np.ones(3), rot_y(np.radians(-170.0)), DIMS)
    mid = interpolate(a, b, 0.5)
    assert np.allclose(mid.location, 0.5)
    assert np.allclose(np.abs(mid.R), np.abs(rot_y(np.pi)), atol=1e-9)


def test_corrections_reattach_after_a_rerun_renumbers_the_landmarks(drive, kitti_camera):
    base = Review(drive, [])
    lid = max(_by_id(base))
    c = _correction(1, "delete", base, landmark=lid)
    # The same drive seen with a decoy first: every landmark id shifts.
    rerun = LandmarkMap(kitti_camera)
    for k in FRAMES:
        cars = ([(9, np.array([0.0, 1.6, 9.0]), 0.0)] if k == 0 else []) + STATIC_CARS
        rerun.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), cars))
    review = Review(rerun, [c])
    new_id, status = review.attachments["c000001"]
    assert status == REATTACHED and new_id != lid
    assert new_id not in _by_id(review)
    far = c.with_(anchors=((10, WorldBox(np.array([50.0, 0, 0]), np.eye(3), DIMS)),), landmark=99)
    assert Review(rerun, [far.with_(fields={"landmark": 99})]).attachments["c000001"][1] == (
        UNATTACHED
    )


def test_conflict_names_the_later_correction_on_the_same_car(drive):
    base = Review(drive, [])
    a, b = sorted(_by_id(base))[:2]
    c = _correction(1, "set_motion", base, seen=50, landmark=a, motion="parked")
    review = Review(drive, [c])
    assert review.conflict([a], seen=50) is c  # committed at 101, after 50
    assert review.conflict([a], seen=101) is None
    assert review.conflict([b], seen=50) is None


def test_mark_reviewed_ranges_are_merged(drive):
    cs = [_correction(1, "mark_reviewed", frames=[0, 4]),
          _correction(2, "mark_reviewed", frames=[5, 9]),
          _correction(3, "mark_reviewed", frames=[20, 22])]  # fmt: skip
    assert Review(drive, cs).reviewed == [(0, 9), (20, 22)]


def test_trim_keeps_a_car_to_its_frames_and_undo_restores_it(drive):
    base = Review(drive, [])
    labels = _by_id(base)
    lid, seen = max(labels.items(), key=lambda kv: len(kv[1]))
    first, last = min(seen) + 3, max(seen) - 4
    review = Review(drive, [_correction(1, "trim", base, landmark=lid, frames=[first, last])])
    after = _by_id(review)
    assert set(after[lid]) == {k for k in seen if first <= k <= last}
    assert all(d.extra["corrections"] == ["c000001"] for d in after[lid].values())
    for other, frames in labels.items():
        if other != lid:
            assert set(after[other]) == set(frames)
    (car,) = [c for c in review.cars_json() if c["id"] == lid]
    assert first <= car["frames"][0] and car["frames"][1] <= last
    with pytest.raises(CorrectionError) as e:
        parse_fields("trim", {"landmark": lid, "frames": [9, 3]})
    assert e.value.field == "frames"


def test_deleting_a_parked_car_keeps_a_moving_car_passing_it(kitti_camera):
    m = LandmarkMap(kitti_camera)
    for k in range(30):  # a car overtakes in the lane of the parked car at 40 m
        cars = [*STATIC_CARS, (7, np.array([4.3, 1.6, 20.0 + 2.0 * k]), 0.0)]
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), cars))
    base = Review(m, [])
    before = _by_id(base, range(30))
    parked = next(i for i, lm in m.state.landmarks.items() if abs(lm.location[2] - 40) < 1)
    moving = next(i for i, lm in m.state.landmarks.items() if lm.status == "moving")
    review = Review(m, [_correction(1, "delete", base, landmark=parked)])
    after = _by_id(review, range(30))
    assert parked not in after
    assert set(after[moving]) == set(before[moving])  # its boxes overlap the deleted one's


def test_hide_takes_a_car_out_of_some_frames_only(drive):
    base = Review(drive, [])
    labels = _by_id(base)
    lid, seen = max(labels.items(), key=lambda kv: len(kv[1]))
    frames = sorted(seen)
    gone = {frames[2], frames[3], frames[-3]}
    cs = [_correction(1, "hide", base, landmark=lid, frames=[frames[2], frames[3]]),
          _correction(2, "hide", base, landmark=lid, frames=[frames[-3], frames[-3]])]  # fmt: skip
    after = _by_id(Review(drive, cs))
    assert set(after[lid]) == set(frames) - gone
    assert set(_by_id(Review(drive, cs[1:]))[lid]) == set(frames) - {frames[-3]}  # undo one


def test_a_box_set_outside_a_trim_extends_it(drive):
    base = Review(drive, [])
    labels = _by_id(base)
    lid, seen = max(labels.items(), key=lambda kv: len(kv[1]))
    frames = sorted(seen)
    trim = _correction(1, "trim", base, landmark=lid, frames=[frames[0], frames[4]])
    d = seen[frames[-1]]
    box = {"dims": list(d.dims), "location": list(d.location), "rotation_y": d.rotation_y}
    pin = _correction(2, "set_box", base, landmark=lid, frame=frames[-1], box=box)
    assert max(_by_id(Review(drive, [trim]))[lid]) == frames[4]
    assert max(_by_id(Review(drive, [trim, pin]))[lid]) == frames[-1]
