"""A drive's detections as files: a folder of per-frame files, or one tracking-layout file."""

from __future__ import annotations

import pytest

from mapping.contracts.detection_files import frame_files, read_drive_detections
from mapping.contracts.detections import Detection
from mapping.contracts.kitti import write_object_labels, write_tracking_labels


def _car(x: float, track: int | None = None) -> Detection:
    return Detection(bbox=(10.0, 20.0, 60.0, 70.0), location=(x, 1.6, 20.0), score=0.9,
                     track_id=track)  # fmt: skip


def test_a_folder_and_a_tracking_file_give_the_same_frames(tmp_path):
    poses = tmp_path / "poses.txt"
    poses.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 4)
    folder = tmp_path / "dets"
    folder.mkdir()
    write_object_labels(folder / "000000.txt", [_car(1.0)], with_score=True)
    write_object_labels(folder / "2.txt", [_car(2.0), _car(3.0)], with_score=True)  # no zeros
    assert sorted(frame_files(folder, poses, 4)) == [0, 2]
    from_folder = read_drive_detections(folder, poses, 4)
    tracking = tmp_path / "tracks.txt"
    write_tracking_labels(tracking, {0: [_car(1.0, 5)], 2: [_car(2.0, 6), _car(3.0, 7)]})
    from_file = read_drive_detections(tracking, poses, 4)
    for got in (from_folder, from_file):
        assert [[d.location[0] for d in frame] for frame in got] == [[1.0], [], [2.0, 3.0], []]


def test_a_file_beyond_the_poses_and_an_empty_folder_are_named(tmp_path):
    poses = tmp_path / "poses.txt"
    poses.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 2)
    folder = tmp_path / "dets"
    folder.mkdir()
    with pytest.raises(ValueError, match="dets"):
        frame_files(folder, poses, 2)  # no detection file at all
    write_object_labels(folder / "000005.txt", [_car(1.0)], with_score=True)
    with pytest.raises(ValueError, match="000005"):
        frame_files(folder, poses, 2)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        frame_files(tmp_path / "nowhere", poses, 2)
