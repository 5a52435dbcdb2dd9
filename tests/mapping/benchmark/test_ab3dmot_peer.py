"""bench/ab3dmot_peer.py and its runner: AB3DMOT's boxes to and from the world frame, into KITTI
labels, and (where its environment exists) the real tracker beside relabel."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench import ab3dmot_peer as peer
from bench.peers.ab3dmot_runner import boxes_to_world
from mapping.benchmark.relabel_benchmark import DEFAULT_DATA
from mapping.contracts.detections import Detection
from mapping.evaluation.kitti_sets import HEADLINE, SETS
from mapping.geometry.boxes import box_corners, box_to_world, project_boxes
from mapping.geometry.transforms import make_transform, rot_y, wrap_angle, yaw_from_rotation
from selfsup3d.command import CommandError


def _pose(yaw: float, pitch: float = 0.0, t=(3.0, -0.2, 12.0)) -> np.ndarray:
    R_pitch = np.array(
        [[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]]
    )
    return make_transform(rot_y(yaw) @ R_pitch, np.array(t))


def _boxes_cam(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 7) h, w, l, x, y, z, rotation_y in front of the camera."""
    dims = rng.uniform([1.4, 1.5, 3.5], [1.7, 1.9, 4.8], (n, 3))
    loc = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(1.4, 1.9, n), rng.uniform(6, 45, n)])
    return np.column_stack([dims, loc, rng.uniform(-np.pi, np.pi, n)])


@pytest.mark.parametrize("n", [0, 1, 7])
@pytest.mark.parametrize("pitch", [0.0, 0.03])
def test_runner_world_boxes_equal_the_projects_box_to_world(rng, n, pitch):
    T = _pose(0.7, pitch)
    boxes = _boxes_cam(rng, n)
    world = boxes_to_world(T, boxes)
    assert world.shape == (n, 7)
    loc_w, R_w = box_to_world(T, boxes[:, 3:6], boxes[:, 6])
    np.testing.assert_allclose(world[:, :3], boxes[:, :3])
    np.testing.assert_allclose(world[:, 3:6], loc_w.reshape(-1, 3), atol=1e-12)
    yaw = np.asarray(yaw_from_rotation(R_w.reshape(-1, 3, 3))).reshape(-1)
    np.testing.assert_allclose(wrap_angle(world[:, 6] - yaw), 0.0, atol=1e-12)


def _tracks(world: np.ndarray, frame: int, observed: int | None = None) -> np.ndarray:
    """Runner output rows (frame, id, h, w, l, x, y, z, yaw, score, observed) of world boxes."""
    n = len(world)
    observed = frame if observed is None else observed
    return np.column_stack(
        [np.full(n, frame), np.arange(n) + 1, world, np.full(n, 0.8), np.full(n, observed)]
    )


@pytest.mark.parametrize("pitch", [0.0, 0.03])
def test_world_round_trip_gives_back_the_camera_boxes_and_their_2d_boxes(rng, kitti_camera, pitch):
    T = np.stack([_pose(0.1, 0.0, (0, 0, 0)), _pose(0.7, pitch)])
    boxes = _boxes_cam(rng, 6)
    labels = peer.tracks_to_labels(kitti_camera, T, _tracks(boxes_to_world(T[1], boxes), 1))
    assert labels[0] == []
    got = sorted(labels[1], key=lambda d: d.track_id)
    assert [d.track_id for d in got] == list(range(1, 7))
    loc = np.array([d.location for d in got])
    np.testing.assert_allclose(loc, boxes[:, 3:6], atol=1e-9)
    ry = np.array([d.rotation_y for d in got])
    # A pitched camera sees the world-vertical box's heading slightly turned.
    np.testing.assert_allclose(wrap_angle(ry - boxes[:, 6]), 0.0, atol=1e-9 + pitch**2)
    np.testing.assert_allclose([d.dims for d in got], boxes[:, :3])
    corners = box_corners(boxes[:, :3], boxes[:, 3:6], ry)
    expected, valid = project_boxes(kitti_camera, corners)  # clipped to the image
    assert valid.all()
    np.testing.assert_allclose([d.bbox for d in got], expected, atol=1e-6)
    for d in got:
        assert d.type == "Car" and d.score == 0.8 and d.extra["coasting"] is False
        assert d.alpha == pytest.approx(wrap_angle(d.rotation_y - np.arctan2(*d.location[::2])))


def test_boxes_behind_the_camera_or_outside_the_image_are_no_labels(kitti_camera):
    T = np.eye(4)[None]
    boxes = np.array(
        [
            [1.5, 1.6, 3.9, 0.0, 1.65, 20.0, 0.0],  # in view
            [1.5, 1.6, 3.9, 0.0, 1.65, -20.0, 0.0],  # behind
            [1.5, 1.6, 3.9, 80.0, 1.65, 10.0, 0.0],  # far to the side
        ]
    )
    tracks = _tracks(boxes, 0, observed=-3)
    labels = peer.tracks_to_labels(kitti_camera, T, tracks)
    assert [d.track_id for d in labels[0]] == [1]
    assert labels[0][0].extra["coasting"] is True
    assert peer.tracks_to_labels(kitti_camera, np.stack([T[0]] * 3), np.zeros((0, 11))) == [
        [],
        [],
        [],
    ]


def test_detection_rows_carry_the_frame_the_box_and_the_score():
    d = Detection(dims=(1.5, 1.6, 3.9), location=(1.0, 1.6, 20.0), rotation_y=0.4, score=0.6)
    rows = peer.detection_rows([[], [d, d.with_(score=None)]])
    np.testing.assert_allclose(
        rows,
        [[1, 1.5, 1.6, 3.9, 1.0, 1.6, 20.0, 0.4, 0.6], [1, 1.5, 1.6, 3.9, 1.0, 1.6, 20.0, 0.4, 1]],
    )
    assert peer.detection_rows([[], []]).shape == (0, 9)


def test_best_setting_is_the_highest_recall_at_the_precision_asked():
    rows = [
        {"source": "a", "recall": 0.9, "precision": 0.94},
        {"source": "b", "recall": 0.7, "precision": 0.99},
        {"source": "c", "recall": 0.8, "precision": 0.95},
    ]
    assert peer.best_setting(rows, 0.95)["source"] == "c"
    assert peer.best_setting(rows, 0.995) is None


def test_a_missing_peer_environment_names_the_command_that_makes_it(tmp_path, capsys):
    with pytest.raises(CommandError, match="make ab3dmot-venv"):
        peer.peer_python(tmp_path / "nothing")
    assert peer.main(["--peer-venv", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "make ab3dmot-venv" in err[0]


def test_the_default_data_is_the_shared_folder_beside_the_repository():
    assert DEFAULT_DATA.resolve() == (peer.ROOT.parent / "shared/data/kitti_tracking").resolve()


@pytest.mark.skipif(
    not (peer.PEER_VENV / "bin" / "python").is_file(),
    reason="no AB3DMOT environment (make ab3dmot-venv)",
)
def test_the_real_tracker_runs_beside_relabel_and_a_dev_choice_carries_over(
    kitti_tracking_dir, tmp_path, capsys
):
    settings = tmp_path / "settings.json"
    settings.write_text(json.dumps([peer.DEFAULTS, {"name": "s0.5", "min_score": 0.5}]))
    common = ["--data", str(kitti_tracking_dir), "--sequences", "0000", "--noise", "default"]
    dev_run = [
        "--settings",
        str(settings),
        "--min-precision",
        "0.5",
        "--out",
        str(tmp_path / "dev"),
    ]
    assert peer.main([*common, *dev_run]) == 0
    dev = json.loads((tmp_path / "dev" / "results.json").read_text())
    rows = dev["noise"]["default"]["rows"]
    assert [r["source"] for r in rows] == ["relabel", "AB3DMOT defaults", "AB3DMOT s0.5"]
    for r in rows:
        assert 0.2 < r["recall"] <= 1 and 0.5 < r["precision"] <= 1
        assert r["frames_per_cpu_second"] > 0 and list(r["sets"]) == list(SETS)  # headline first
        for by_set in r["sets"].values():
            assert set(by_set["evaluations"]) == {"all", "static", "moving"}
        headline = r["sets"][HEADLINE]["evaluations"]["all"]
        assert (r["recall"], r["precision"]) == (headline["recall"], headline["precision"])
    best = dev["noise"]["default"]["best"]
    assert best == max(rows[1:], key=lambda r: r["recall"])["setting"]
    # The held-out run (here the same sequence) runs the defaults and the dev run's choice.
    heldout_run = ["--best-from", str(tmp_path / "dev" / "results.json"), "--out", str(tmp_path)]
    assert peer.main([*common, *heldout_run]) == 0
    out = capsys.readouterr().out
    assert "| AB3DMOT defaults |" in out and f"| AB3DMOT {best['name']} (best on dev) |" in out
