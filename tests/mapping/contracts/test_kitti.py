"""KITTI readers and writers: round trips, real files, and errors that name file, line, field."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapping.contracts.detections import Detection, as_arrays
from mapping.contracts.kitti import (
    KittiFormatError,
    format_object_line,
    parse_object_line,
    read_calib_file,
    read_object_labels,
    read_poses,
    read_projection,
    read_times,
    read_tracking_labels,
    write_calib_file,
    write_object_labels,
    write_poses,
    write_tracking_labels,
)
from mapping.geometry.transforms import is_rigid, transform_points

LINE = "Car 0.00 1 -1.57 100.0 120.0 200.0 180.0 1.50 1.60 3.90 -2.0 1.65 15.0 -1.70"


def test_parse_object_line_fields():
    det = parse_object_line(LINE)
    assert det.type == "Car" and det.occluded == 1 and det.score is None
    assert det.bbox == (100.0, 120.0, 200.0, 180.0)
    assert det.dims == (1.5, 1.6, 3.9) and det.location == (-2.0, 1.65, 15.0)
    assert det.rotation_y == pytest.approx(-1.7)
    assert parse_object_line(LINE + " 0.87").score == pytest.approx(0.87)


def test_object_labels_round_trip(tmp_path, rng):
    dets = [
        Detection(
            type="Car",
            truncated=float(rng.uniform(0, 1)),
            occluded=int(rng.integers(0, 3)),
            alpha=float(rng.uniform(-3, 3)),
            bbox=tuple(rng.uniform(0, 300, 4)),
            dims=tuple(rng.uniform(1, 5, 3)),
            location=tuple(rng.uniform(-10, 40, 3)),
            rotation_y=float(rng.uniform(-3, 3)),
            score=float(rng.uniform(0, 1)),
        )
        for _ in range(5)
    ]
    path = tmp_path / "000000.txt"
    write_object_labels(path, dets)
    back = read_object_labels(path)
    assert len(back) == 5
    a, b = as_arrays(dets), as_arrays(back)
    for key in ("bbox", "dims", "location", "rotation_y", "alpha", "score"):
        np.testing.assert_allclose(a[key], b[key], atol=1e-5)
    write_object_labels(path, dets, with_score=False)
    assert all(d.score is None for d in read_object_labels(path))
    write_object_labels(path, [])
    assert read_object_labels(path) == [] and path.read_text() == ""


def test_format_line_is_kitti_compatible():
    tokens = format_object_line(parse_object_line(LINE)).split()
    assert len(tokens) == 15 and tokens[0] == "Car" and tokens[2] == "1"


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("Car 0 0 0 1 2 3", "line"),
        (LINE.replace("15.0", "abc"), "z"),
        (LINE.replace("1.60", "nan"), "w"),
        (LINE.replace(" 1 -1.57", " 1.5 -1.57"), "occluded"),
    ],
)
def test_malformed_object_line_names_file_line_field(tmp_path, text, field):
    path = tmp_path / "bad.txt"
    path.write_text(LINE + "\n\n" + text + "\n")
    with pytest.raises(KittiFormatError) as info:
        read_object_labels(path)
    err = info.value
    assert err.line == 3 and err.field == field and str(path) in str(err)
    assert f":3: field {field!r}" in str(err)


def test_calib_files(tmp_path, kitti_tracking_dir):
    P2 = read_projection(kitti_tracking_dir / "calib" / "0000.txt")
    assert P2.shape == (3, 4) and P2[0, 0] == pytest.approx(721.5377)
    calib = {"P0": np.arange(12.0), "P2": P2.ravel(), "R0_rect": np.eye(3).ravel()}
    write_calib_file(tmp_path / "c.txt", calib)
    back = read_calib_file(tmp_path / "c.txt")
    assert set(back) == set(calib)
    np.testing.assert_allclose(back["P2"], P2.ravel())
    # Odometry calib.txt sometimes has no colon after the key.
    (tmp_path / "odo.txt").write_text("P0 1 0 0 0 0 1 0 0 0 0 1 0\nP2: " + " ".join(["1"] * 12))
    odo = read_calib_file(tmp_path / "odo.txt")
    assert odo["P0"].size == 12 and odo["P2"].size == 12
    with pytest.raises(KittiFormatError, match="P3"):
        read_projection(tmp_path / "odo.txt", "P3")


def test_poses_round_trip_and_real_file(tmp_path, kitti_tracking_dir):
    poses = read_poses(kitti_tracking_dir / "poses" / "0000.txt")
    assert poses.shape == (154, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    assert all(is_rigid(T, tol=1e-4) for T in poses)
    write_poses(tmp_path / "p.txt", poses)
    np.testing.assert_allclose(read_poses(tmp_path / "p.txt"), poses, atol=1e-8)


def test_poses_errors(tmp_path):
    good = "1 0 0 0 0 1 0 0 0 0 1 0"
    (tmp_path / "short.txt").write_text(good + "\n1 0 0\n")
    with pytest.raises(KittiFormatError, match=r"short.txt:2: field 'pose'"):
        read_poses(tmp_path / "short.txt")
    (tmp_path / "scaled.txt").write_text("2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(KittiFormatError, match="not a rigid transform"):
        read_poses(tmp_path / "scaled.txt")


def test_tracking_labels_real(kitti_tracking_dir):
    frames = read_tracking_labels(kitti_tracking_dir / "label_02" / "0000.txt")
    assert min(frames) == 0 and max(frames) <= 153
    first = frames[0]
    assert any(d.type == "DontCare" and d.track_id == -1 for d in first)
    van = next(d for d in first if d.track_id == 0)
    assert van.type == "Van" and van.location[2] == pytest.approx(13.410495)


def test_tracking_labels_round_trip(tmp_path, kitti_tracking_dir):
    """The real file written back reads as the same objects (its six decimals, and scores
    when asked for); a detection without a track is written as track −1."""
    frames = read_tracking_labels(kitti_tracking_dir / "label_02" / "0000.txt")
    write_tracking_labels(tmp_path / "t.txt", frames)
    again = read_tracking_labels(tmp_path / "t.txt")
    assert sorted(again) == sorted(frames)
    for k in frames:
        assert [format_object_line(d) for d in again[k]] == [
            format_object_line(d) for d in frames[k]
        ]
        assert [d.track_id for d in again[k]] == [d.track_id for d in frames[k]]
    scored = {5: [parse_object_line(LINE).with_(score=0.25)]}
    write_tracking_labels(tmp_path / "s.txt", scored, with_score=True)
    (back,) = read_tracking_labels(tmp_path / "s.txt")[5]
    assert back.track_id == -1 and back.score == pytest.approx(0.25)


def test_static_car_is_static_in_the_world(kitti_tracking_dir):
    """The data's own claim: static cars stay within 1 m in the world frame over their track."""
    frames = read_tracking_labels(kitti_tracking_dir / "label_02" / "0000.txt")
    poses = read_poses(kitti_tracking_dir / "poses" / "0000.txt")
    tracks: dict[int, list[np.ndarray]] = {}
    for f, dets in frames.items():
        for d in dets:
            if d.type == "Car":
                tracks.setdefault(d.track_id, []).append(
                    transform_points(poses[f], np.array(d.location))
                )
    spreads = [np.ptp(np.array(p), axis=0).max() for p in tracks.values() if len(p) > 5]
    assert sum(s < 1.0 for s in spreads) >= 3


def test_tracking_label_errors(tmp_path):
    (tmp_path / "t.txt").write_text("x 0 " + LINE + "\n")
    with pytest.raises(KittiFormatError, match="field 'frame'"):
        read_tracking_labels(tmp_path / "t.txt")


def test_times(tmp_path):
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.2\n")
    np.testing.assert_allclose(read_times(tmp_path / "times.txt"), [0.0, 0.1, 0.2])


def test_detection_dict_is_asdict():
    import dataclasses

    d = Detection("Van", 0.25, 1, -0.5, (1.0, 2.0, 30.0, 40.0), (1.5, 1.6, 4.0), (1.0, 1.5, 20.0),
                  0.3, 0.9, 1.2, 0.1, 7, {"revision": 3, "n_obs": [1, 2]})  # fmt: skip
    reference = dataclasses.asdict(d)
    for key in ("bbox", "dims", "location"):
        reference[key] = list(reference[key])
    assert d.as_dict() == reference
    assert list(d.as_dict()) == list(reference)
    assert d.as_dict()["extra"] is not d.extra  # a copy, like asdict


def test_detection_dict_round_trip():
    det = parse_object_line(LINE + " 0.5").with_(sigma_depth=0.7, track_id=3)
    assert Detection.from_dict(det.as_dict()) == det
    assert as_arrays([])["bbox"].shape == (0, 4)


def test_a_detection_of_numpy_scalars_is_json_ready():
    """``as_dict`` is JSON-ready whatever the numbers' types (a track id from a NumPy array
    is an ``np.int64``, which ``json`` refuses); Python values are left as they are."""
    d = Detection(
        occluded=np.int32(1), bbox=(np.float32(1.5), 2, 3.0, 4), score=np.float32(0.5),
        track_id=np.int64(3),
    )  # fmt: skip
    data = json.loads(json.dumps(d.as_dict()))
    assert data["track_id"] == 3 and data["occluded"] == 1 and data["score"] == 0.5
    assert data["bbox"] == [1.5, 2, 3.0, 4] and isinstance(d.as_dict()["bbox"][1], int)
    assert Detection.from_dict(data) == Detection.from_dict(d.as_dict())
