"""The experiment's evaluation choices: moderate cars at the rendered scale, the common set."""

from __future__ import annotations

import math

import pytest

from mapping.contracts.detections import UNKNOWN_ALPHA, Detection, heading_known
from mapping.evaluation.metrics import MODERATE
from trainer.experiment import common_set, moderate_for
from trainer.report import common_table
from trainer.selftrain import with_estimated_headings, without_headings


def _result(cars: list[str], pred_z: list[float], pred_alpha: list[float]) -> dict:
    n = len(cars)
    pairs = {"car": cars, "gt_z": [10.0] * n, "pred_z": pred_z, "gt_alpha": [0.0] * n}
    return {"pairs": {**pairs, "pred_alpha": pred_alpha}}


def test_moderate_threshold_scales_with_the_image_height():
    assert moderate_for(375).min_height == MODERATE.min_height
    assert moderate_for(192).min_height == pytest.approx(25.0 * 192 / 375)
    assert moderate_for(192).max_occluded == MODERATE.max_occluded


def test_common_set_compares_the_same_cars():
    results = {
        "baseline": _result(["f/0", "f/1", "g/0"], [11.0, 12.0, 13.0], [0.1, 0.2, 0.3]),
        "proposed": _result(["f/1", "g/0"], [10.5, 10.5], [0.05, 0.05]),
        # The upper bound also finds a far car with a large error: its own tables would
        # average that in, the common set leaves it out.
        "upper": _result(["f/0", "f/1", "g/0", "g/1"], [10.0, 10.0, 10.0, 30.0], [0, 0, 0, 1]),
    }
    common = common_set(results)
    assert {c["cars"] for c in common.values()} == {2}
    assert common["baseline"]["depth"]["abs_rel"] == pytest.approx((0.2 + 0.3) / 2)
    assert common["upper"]["depth"]["abs_rel"] == 0.0
    assert common["proposed"]["viewpoint"]["med_err_deg"] == pytest.approx(math.degrees(0.05))
    table = common_table({"splits": [{"common": common}]})
    # Gap closed on AbsRel: (0.25 − 0.05) / (0.25 − 0) = 0.80.
    row = next(line for line in table.splitlines() if line.startswith("| proposed"))
    assert row.split("|")[-3].strip() == "0.80"


def test_common_table_is_empty_without_common_sets():
    assert common_table({"splits": [{"results": {}}]}) == ""


def test_synthetic_map_settings_stay_with_the_synthetic_world(tmp_path):
    from mapping.map.config import LabelOptions, MapConfig
    from trainer.experiment import SYNTHETIC_MAP_OPTIONS, make_config

    labeling = make_config("quick", tmp_path).labeling
    fusion = {**SYNTHETIC_MAP_OPTIONS["fusion"], "weighting": "score"}
    assert labeling.map_options("score") == {**SYNTHETIC_MAP_OPTIONS, "fusion": fusion}
    labeling = make_config("quick", tmp_path, data=tmp_path).labeling
    assert labeling.map_options("sigma") == {"fusion": {"weighting": "sigma"}}
    chosen = MapConfig(labels=LabelOptions(min_observations=4))
    labeling = make_config("quick", tmp_path, data=tmp_path, map_config=chosen).labeling
    assert labeling.map_options("score") == {
        "labels": {"min_observations": 4},
        "fusion": {"weighting": "score"},
    }


def test_experiment_config_is_typed_and_seeds_its_trainings(tmp_path):
    from trainer.config import TrainConfig
    from trainer.experiment import make_config

    cfg = make_config("smoke", tmp_path, seed=7, threads=1, finetune_epochs=2)
    assert isinstance(cfg.finetune.train, TrainConfig)
    assert isinstance(cfg.baseline.train, TrainConfig)
    assert cfg.finetune.train.optim.epochs == 2 and cfg.finetune.epoch_size == 16
    assert {cfg.seed, cfg.finetune.train.seed, cfg.baseline.train.seed} == {7}
    assert cfg.baseline.train.threads == cfg.finetune.train.threads == 1
    assert cfg.as_dict()["world"]["source_frames"] == 24


def test_the_control_labels_are_naive_without_headings():
    naive = {3: [Detection(alpha=0.4, rotation_y=0.9, score=0.8)], 4: []}
    control = without_headings(naive)
    assert control.keys() == naive.keys() and control[4] == []
    assert control[3][0].alpha == UNKNOWN_ALPHA and not heading_known(control[3][0].alpha)
    assert control[3][0].with_(alpha=0.4) == naive[3][0]  # nothing else changes


def test_estimated_headings_come_from_rotation_y():
    known = Detection(alpha=0.3, rotation_y=1.0, location=(2.0, 1.5, 20.0))
    unknown = Detection(alpha=UNKNOWN_ALPHA, rotation_y=1.0, location=(2.0, 1.5, 20.0))
    out = with_estimated_headings({0: [known, unknown]})[0]
    assert out[0] is known  # a vouched heading is kept as it is
    assert out[1].alpha == pytest.approx(1.0 - math.atan2(2.0, 20.0))


def test_label_frames_draw_unvouched_headings_dashed_without_a_front():
    import numpy as np

    from mapping.contracts.detections import UNKNOWN_ALPHA, Detection
    from mapping.geometry.camera import Camera
    from trainer.report import draw_label, heading_vouched

    camera = Camera.from_K([400.0, 0, 320, 0, 400.0, 100, 0, 0, 1], 640, 200)
    car = Detection(alpha=0.3, bbox=(0, 0, 1, 1), dims=(1.5, 1.6, 3.9), location=(1.0, 1.6, 12.0),
                    rotation_y=0.38)  # fmt: skip
    unknown = car.with_(alpha=UNKNOWN_ALPHA)
    assert heading_vouched(car) and not heading_vouched(unknown)
    assert not heading_vouched(car.with_(extra={"heading_vouched": False}))
    solid, dashed = (np.zeros((200, 640, 3), np.uint8) for _ in range(2))
    draw_label(solid, camera, car, (255, 255, 255))
    draw_label(dashed, camera, unknown, (255, 255, 255))
    lit_solid, lit_dashed = (int((c > 0).any(axis=2).sum()) for c in (solid, dashed))
    assert 0 < lit_dashed < 0.7 * lit_solid  # gaps in every edge, and no crossed front face


def test_split_gap_table_shows_each_split_and_the_folded_heading_gap():
    from trainer.report import split_gap_table

    def result(abs_rel, med, folded):
        return {"depth": {"abs_rel": abs_rel},
                "viewpoint": {"med_err_deg": med, "med_err_folded_deg": folded}}  # fmt: skip

    report = {"splits": [
        {"split": 0, "results": {"baseline": result(0.2, 90.0, 10.0),
                                 "proposed": result(0.1, 50.0, 6.0),
                                 "upper": result(0.0, 10.0, 2.0)},
         "common": {"baseline": result(0.2, 20.0, 10.0),  # the cars every model detects
                    "proposed": result(0.05, 15.0, 6.0),
                    "upper": result(0.0, 0.0, 2.0)}},
        {"split": 1, "results": {"baseline": result(0.1, 8.0, 8.0),
                                 "naive": result(0.12, 8.0, 8.0),
                                 "upper": result(0.1, 8.0, 8.0)}},
    ]}  # fmt: skip
    rows = [line.split(" | ") for line in split_gap_table(report).splitlines()[2:]]
    assert rows[0][:4] == ["| 0", "proposed (map, score-weighted)", "0.50", "0.50"]
    assert rows[0][5] == "0.50" and rows[0][4] == "90.0 → 10.0"
    assert rows[0][7] == "0.75 / 0.25 |"  # over the same cars
    # No gap to close (baseline = upper bound): no share, not a division by zero.
    assert rows[1][2:4] == ["–", "–"] and rows[1][7] == "– / – |"
