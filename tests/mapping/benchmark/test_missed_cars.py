"""Why cars go unlabelled: the labeler's fates of each landmark, and the benchmark's tally."""

from __future__ import annotations

import json
from collections import Counter

from mapping.benchmark.cli_bench_relabel import main
from mapping.benchmark.missed_cars import NEVER_DETECTED, NEVER_TAKEN_IN, OFF_TARGET, missed_cars
from mapping.contracts.detections import Detection
from mapping.evaluation import metrics
from mapping.evaluation.kitti_sets import SETS
from mapping.labels import labeling
from mapping.labels import support as support
from mapping.landmark_map import LandmarkMap
from mapping.map.config import LabelOptions, MapConfig
from tests.mapping.drives import STATIC_CARS, ego_pose, observe


def test_each_landmark_near_a_frame_gets_its_fate(kitti_camera):
    """A well-seen parked car is labelled; one seen weakly is unconfirmed; one seen twice is
    young; one seen long ago, in frames 0-3 only, was last seen too far back."""
    strong, weak, brief = STATIC_CARS
    m = LandmarkMap(kitti_camera, MapConfig())
    for k in range(12):
        dets = observe(kitti_camera, ego_pose(k), [strong])
        dets += observe(kitti_camera, ego_pose(k), [weak], score=0.5)
        if k in (10, 11):
            dets += observe(kitti_camera, ego_pose(k), [brief], score=0.6)
        m.add_frame(k, ego_pose(k), dets)
    fates: dict[int, str] = {}
    labels = m.labels_for_frame(11, fates)
    ids = {det.track_id: lid for det, lid in zip(
        observe(kitti_camera, ego_pose(11), STATIC_CARS), m.assignments(11), strict=True)}  # fmt: skip
    assert [lab.track_id for lab in labels] == [ids[strong[0]]]
    assert fates[ids[strong[0]]] == labeling.LABELLED
    assert fates[ids[weak[0]]] == support.UNCONFIRMED
    assert fates[ids[brief[0]]] == support.YOUNG
    assert set(fates.values()) <= set(labeling.FATES)
    # The fates are bookkeeping only: the labels are the same without them.
    assert m.labels_for_frame(11) == labels


def test_a_hidden_landmark_is_named_as_such(kitti_camera):
    """Two parked cars one behind the other on one line of sight: the far one is hidden where
    labels.hide_coverage says so; by default it is labelled, largely occluded."""
    near = (1, STATIC_CARS[0][1] * [1.0, 1.0, 1.0], 0.3)
    far = (2, STATIC_CARS[0][1] * [2.0, 1.0, 2.0], 0.3)
    m = LandmarkMap(kitti_camera, MapConfig(labels=LabelOptions(hide_coverage=0.9)))
    by_default = LandmarkMap(kitti_camera, MapConfig())
    for k in range(10):
        m.add_frame(k, ego_pose(0.0), observe(kitti_camera, ego_pose(0.0), [near, far]))
        by_default.add_frame(k, ego_pose(0.0), observe(kitti_camera, ego_pose(0.0), [near, far]))
    fates: dict[int, str] = {}
    m.labels_for_frame(5, fates)
    assert sorted(fates.values()) == sorted([labeling.LABELLED, labeling.HIDDEN])
    assert [d.occluded for d in by_default.labels_for_frame(5)] == [0, 2]


def _car(track, box=(100.0, 100.0, 200.0, 180.0), score=0.9):
    return Detection(type="Car", bbox=box, dims=(1.5, 1.6, 3.9), location=(0.0, 1.6, 20.0),
                     score=score, track_id=track, extra={"gt_track_id": track})  # fmt: skip


def test_the_tally_names_each_missed_car_by_what_the_map_did():
    gt = {0: [_car(1), _car(2, (300.0, 100.0, 400.0, 180.0)), _car(3, (500.0, 90.0, 600.0, 190.0)),
              _car(4, (700.0, 100.0, 800.0, 180.0))]}  # fmt: skip
    # Track 1 was never detected; track 2 was, below the intake; track 3 went to landmark 7,
    # unconfirmed; track 4 went to landmark 8, labelled, but off its box.
    detections = [[_car(2, gt[0][1].bbox, 0.1), _car(3, gt[0][2].bbox), _car(4, gt[0][3].bbox)]]
    assignments = [[None, 7, 8]]
    labels = [[_car(None, (650.0, 100.0, 720.0, 180.0)).with_(extra={})]]
    fates = [{7: support.UNCONFIRMED, 8: labeling.LABELLED}]
    matches = [metrics.match_frame(labels[0], gt[0])]
    missed, care = missed_cars(detections, assignments, gt, matches, fates, moving={4})
    assert care == Counter({"static": 3, "moving": 1})
    assert missed == Counter({
        ("static", NEVER_DETECTED): 1, ("static", NEVER_TAKEN_IN): 1,
        ("static", support.UNCONFIRMED): 1, ("moving", OFF_TARGET): 1,
    })  # fmt: skip


def test_bench_relabel_accounts_for_every_missed_car_of_every_set(kitti_tracking_dir, tmp_path):
    argv = ["--data", str(kitti_tracking_dir), "--sequences", "0000", "--noise", "calibrated"]
    assert main([*argv, "--out", str(tmp_path)]) == 0
    evaluations = json.loads((tmp_path / "results.json").read_text())["evaluations"]
    by_set = json.loads((tmp_path / "misses.json").read_text())
    assert list(by_set) == list(evaluations) == list(SETS)
    for key, misses in by_set.items():
        results = evaluations[key]["relabel"]["all"]
        missed = sum(n for group in ("static", "moving") for n in misses.get(group, {}).values())
        assert missed == results["n_gt"] - results["tp"], key
        assert sum(misses["evaluated"].values()) == results["n_gt"], key
    assert sum(by_set["all_in_view"]["static"].values()) > 0
    # All in view holds the cars the others do and more (truncated ones, those in part hidden).
    assert by_set["all_in_view"]["evaluated"]["static"] > by_set["hard"]["evaluated"]["static"]
    assert (tmp_path / "report.md").read_text().count("Missed cars by the map's reason") == 4
