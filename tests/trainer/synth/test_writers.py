"""Datasets and sequences on disk: KITTI layouts, round trips, static world, determinism."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from mapping.contracts.kitti import (
    read_calib_file,
    read_object_labels,
    read_poses,
    read_projection,
    read_times,
    read_tracking_labels,
)
from mapping.geometry.transforms import invert_transform, is_rigid, transform_points
from trainer.synth import kitti_camera
from trainer.synth.scenes import render_dataset_frame
from trainer.synth.writers import write_dataset, write_sequences

CAMERA = kitti_camera(621, 188)


def _digest(root) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    manifest = write_dataset(out, "target", 3, seed=5, camera=CAMERA, workers=1)
    return out, manifest


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq")
    manifest = write_sequences(out, "source", 2, 8, seed=3, camera=CAMERA, workers=1)
    return out, manifest


def test_dataset_layout_and_label_round_trip(dataset):
    out, manifest = dataset
    assert manifest["counts"]["frames"] == 3 and manifest["domain"]["name"] == "target"
    assert json.loads((out / "manifest.json").read_text()) == manifest
    for i in range(3):
        name = f"{i:06d}"
        assert (out / "image_2" / f"{name}.png").is_file()
        labels = read_object_labels(out / "label_2" / f"{name}.txt")
        expected = render_dataset_frame("target", 5, i, CAMERA).labels
        assert len(labels) == len(expected) > 0
        for got, want in zip(labels, expected, strict=True):
            assert got.type == want.type and got.occluded == want.occluded
            np.testing.assert_allclose(got.bbox, want.bbox, atol=1e-6)
            np.testing.assert_allclose(got.location, want.location, atol=1e-6)
            np.testing.assert_allclose(got.dims, want.dims, atol=1e-6)
            assert abs(got.rotation_y - want.rotation_y) < 1e-6
            assert abs(got.alpha - want.alpha) < 1e-6
            assert abs(got.truncated - want.truncated) <= 0.005
        np.testing.assert_allclose(read_projection(out / "calib" / f"{name}.txt"), CAMERA.P)
        calib = read_calib_file(out / "calib" / f"{name}.txt")
        assert {"P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"} <= set(calib)


def test_same_seed_same_bytes_regardless_of_workers(dataset, tmp_path):
    out, _ = dataset
    write_dataset(tmp_path, "target", 3, seed=5, camera=CAMERA, workers=2)
    assert _digest(tmp_path) == _digest(out)
    other = tmp_path / "other"
    write_dataset(other, "target", 1, seed=6, camera=CAMERA)
    assert _digest(other)["image_2/000000.png"] != _digest(out)["image_2/000000.png"]


def test_sequence_layout_poses_and_times(sequences):
    out, manifest = sequences
    assert manifest["count"] == 2 and len(manifest["sequences"]) == 2
    for seq in ("00", "01"):
        poses = read_poses(out / "poses" / f"{seq}.txt")
        assert poses.shape == (8, 4, 4) and all(is_rigid(T) for T in poses)
        np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        assert np.all((steps > 0.4) & (steps < 1.6))  # 4–16 m/s at 10 Hz, smooth
        times = read_times(out / "sequences" / seq / "times.txt")
        np.testing.assert_allclose(times, np.arange(8) / 10.0, atol=1e-9)
        np.testing.assert_allclose(read_projection(out / "sequences" / seq / "calib.txt"), CAMERA.P)
        assert len(list((out / "sequences" / seq / "image_2").glob("*.png"))) == 8
        # The pipeline's folders hold no ground truth.
        assert not list((out / "sequences" / seq).rglob("label*"))


def test_static_cars_keep_their_world_position(sequences):
    out, _ = sequences
    checked_static = checked_moving = 0
    for seq in ("00", "01"):
        poses = read_poses(out / "poses" / f"{seq}.txt")
        tracks = read_tracking_labels(out / "ground_truth" / seq / "label_02.txt")
        info = json.loads((out / "ground_truth" / seq / "tracks.json").read_text())["tracks"]
        per_track: dict[int, list[np.ndarray]] = {}
        for frame, dets in tracks.items():
            for det in dets:
                if det.type != "Car":
                    continue
                p = transform_points(poses[frame], np.array(det.location))
                per_track.setdefault(det.track_id, []).append(p)
        for track, points in per_track.items():
            if len(points) < 3:
                continue
            spread = np.ptp(np.array(points), axis=0).max()
            if info[str(track)]["moving"]:
                checked_moving += 1
                assert spread > 0.5
            else:
                checked_static += 1
                assert spread < 1e-4, (seq, track, spread)
        # Per-frame object files agree with the tracking file.
        objects = read_object_labels(out / "ground_truth" / seq / "label_2" / "000003.txt")
        assert len(objects) == len(tracks.get(3, []))
    assert checked_static >= 5 and checked_moving >= 1


def test_sequences_are_deterministic(sequences, tmp_path):
    out, _ = sequences
    write_sequences(tmp_path, "source", 2, 8, seed=3, camera=CAMERA, workers=2)
    assert _digest(tmp_path) == _digest(out)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="frames"):
        write_dataset("/nonexistent", "source", 0)
    with pytest.raises(ValueError, match="unknown domain"):
        write_dataset("/nonexistent", "winter", 1)
    with pytest.raises(ValueError, match="count and frames"):
        write_sequences("/nonexistent", "source", 1, 0)


def test_world_frame_of_poses_is_the_first_camera(sequences):
    out, _ = sequences
    poses = read_poses(out / "poses" / "00.txt")
    # Relative motion between frames is a small forward step (z) in the camera frame.
    step = invert_transform(poses[0]) @ poses[1]
    assert step[2, 3] > 0.4 and abs(step[0, 3]) < 0.2 and abs(step[1, 3]) < 0.1
