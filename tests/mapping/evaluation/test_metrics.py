"""The paper's metrics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.contracts.detections import UNKNOWN_ALPHA, Detection
from mapping.evaluation.metrics import (
    MODERATE,
    association_purity,
    average_precision,
    depth_metrics,
    evaluate,
    match_frame,
    viewpoint_metrics,
)


def car(box, z=10.0, alpha=0.0, score=None, occluded=0, type_="Car", truncated=0.0):
    return Detection(
        type=type_,
        bbox=tuple(map(float, box)),
        location=(0.0, 1.6, z),
        alpha=alpha,
        score=score,
        occluded=occluded,
        truncated=truncated,
    )


def test_depth_metrics_hand_computed():
    m = depth_metrics(np.array([10.0, 22.0]), np.array([10.0, 20.0]))
    assert m["delta_1.25"] == 1.0
    assert m["abs_rel"] == pytest.approx((0 + 2 / 20) / 2)
    assert m["sq_rel"] == pytest.approx((0 + 4 / 20) / 2)
    assert m["rmse"] == pytest.approx(math.sqrt(2.0))
    assert m["rmse_log"] == pytest.approx(math.sqrt(math.log(1.1) ** 2 / 2))
    assert depth_metrics(np.array([13.0]), np.array([10.0]))["delta_1.25"] == 0.0
    empty = depth_metrics(np.zeros(0), np.zeros(0))
    assert empty["count"] == 0 and math.isnan(empty["abs_rel"])
    with pytest.raises(ValueError, match="equal"):
        depth_metrics(np.zeros(2), np.zeros(3))


def test_viewpoint_metrics_wrap_around():
    pred = np.array([np.pi - 0.1, 0.0, 0.0, 0.0])
    gt = np.array([-np.pi + 0.1, np.radians(40), np.radians(20), np.radians(100)])
    m = viewpoint_metrics(pred, gt)
    assert m["acc_pi_4"] == pytest.approx(3 / 4)  # 0.2 rad, 40°, 20° < 45°
    assert m["acc_pi_6"] == pytest.approx(2 / 4)  # 0.2 rad (11.5°), 20°
    assert m["med_err_deg"] == pytest.approx((20 + 40) / 2)  # errors 11.5°, 20°, 40°, 100°
    # Folded: 11.5°, 20°, 40°, 80° (100° is an axis 80° off, read front to back).
    assert m["med_err_folded_deg"] == pytest.approx((20 + 40) / 2)
    assert m["flip_rate"] == pytest.approx(1 / 4)


def test_viewpoint_metrics_fold_front_back_flips():
    """Cars read front to back (error π − ε) have a folded error of ε."""
    gt = np.radians([10.0, 50.0, -70.0, 120.0])
    pred = np.angle(np.exp(1j * (gt + np.pi + np.radians([2.0, -3.0, 4.0, 0.0]))))  # in (−π, π]
    m = viewpoint_metrics(pred, gt)
    assert m["med_err_deg"] == pytest.approx(180 - 2.5)
    assert m["med_err_folded_deg"] == pytest.approx(2.5)
    assert m["flip_rate"] == 1.0


def test_match_frame_greedy_ignores_and_false_positives():
    gts = [
        car((100, 100, 200, 200)),
        car((300, 100, 400, 200), occluded=3),  # outside the filter: ignored
        car((500, 100, 600, 200), type_="Van"),  # other class: ignored
        Detection(type="DontCare", bbox=(700.0, 100.0, 900.0, 200.0)),
    ]
    preds = [
        car((102, 101, 201, 199), score=0.9),  # TP
        car((104, 100, 204, 200), score=0.8),  # duplicate of the same car: FP
        car((301, 100, 401, 200), score=0.7),  # on ignored GT
        car((505, 100, 600, 200), score=0.7),  # on the Van: ignored
        car((720, 120, 800, 180), score=0.6),  # inside DontCare: ignored
        car((1000, 100, 1100, 110), score=0.6),  # 10 px tall, matches nothing: ignored
        car((1000, 100, 1100, 200), score=0.5),  # FP
    ]
    m = match_frame(preds, gts)
    assert [(i, j) for i, j, _ in m.matches] == [(0, 0)]
    assert sorted(m.false_positives) == [1, 6]
    assert sorted(m.ignored) == [2, 3, 4, 5]
    assert m.care == [0] and m.missed == []


def test_match_frame_prefers_higher_score():
    gts = [car((100, 100, 200, 200))]
    preds = [car((100, 100, 200, 200), score=0.3), car((110, 100, 200, 200), score=0.9)]
    m = match_frame(preds, gts)
    assert m.matches[0][0] == 1 and m.false_positives == [0]


def test_average_precision_hand_computed():
    # 2 GT; ranked TP, FP, TP: precision 1 up to recall 0.5, 2/3 up to recall 1.
    ap = average_precision(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 2)
    assert ap == pytest.approx((20 * 1.0 + 20 * (2 / 3)) / 40)
    assert average_precision(np.zeros(0), np.zeros(0, bool), 3) == 0.0
    assert math.isnan(average_precision(np.zeros(0), np.zeros(0, bool), 0))
    perfect = average_precision(np.array([0.5, 0.4]), np.array([True, True]), 2)
    assert perfect == 1.0


def test_evaluate_tables_and_groups():
    frames = [
        ([car((100, 100, 200, 200), z=5.0, score=0.9)], [car((100, 100, 200, 200), z=5.5)]),
        (
            [car((100, 100, 200, 200), z=30.0, alpha=1.0, score=0.8)],
            [car((100, 100, 200, 200), z=25.0, alpha=0.0), car((300, 100, 400, 200), z=45.0)],
        ),
    ]
    ev = evaluate(frames, group_of=lambda g: "near" if g.depth < 20 else "far")
    assert (ev.n_gt, ev.tp, ev.fp) == (3, 2, 0)
    assert ev.recall == pytest.approx(2 / 3) and ev.precision == 1.0
    assert ev.depth["count"] == 2
    assert ev.depth["abs_rel"] == pytest.approx((0.5 / 5.5 + 5 / 25) / 2)
    rows = {r["interval"]: r for r in ev.per_interval}
    assert list(rows) == ["0-10", "10-20", "20-30", "30-40", "40-50", "50+"]
    assert rows["0-10"]["n_gt"] == 1 and rows["0-10"]["recall"] == 1.0
    assert rows["40-50"]["n_gt"] == 1 and rows["40-50"]["recall"] == 0.0
    assert math.isnan(rows["10-20"]["recall"])
    assert ev.groups["far"] == {"n_gt": 2, "tp": 1, "recall": 0.5}
    md = ev.markdown("demo")
    assert "### demo" in md and "| 40-50 | 1 |" in md
    assert ev.as_dict()["per_interval"][0]["interval"] == "0-10"


def test_unknown_headings_count_for_depth_not_viewpoint():
    frames = [
        (
            [car((100, 100, 200, 200), z=10.0, alpha=0.5, score=0.9),
             car((300, 100, 400, 200), z=22.0, alpha=UNKNOWN_ALPHA, score=0.8)],
            [car((100, 100, 200, 200), z=10.0, alpha=0.0), car((300, 100, 400, 200), z=20.0)],
        ),
    ]  # fmt: skip
    ev = evaluate(frames)
    assert ev.tp == 2 and ev.depth["count"] == 2
    assert ev.viewpoint["count"] == 1
    assert ev.viewpoint["med_err_deg"] == pytest.approx(math.degrees(0.5))
    rows = {r["interval"]: r for r in ev.per_interval}
    assert rows["20-30"]["abs_rel"] == pytest.approx(0.1) and math.isnan(
        rows["20-30"]["med_err_deg"]
    )


def test_moderate_filter():
    assert MODERATE.admits(car((0, 0, 10, 30)))
    assert not MODERATE.admits(car((0, 0, 10, 20)))
    assert not MODERATE.admits(car((0, 0, 10, 30), occluded=3))
    assert not MODERATE.admits(car((0, 0, 10, 30), truncated=0.8))


def test_association_purity():
    assert association_purity([(1, 7), (1, 7), (1, 8), (2, 9)]) == pytest.approx(3 / 4)
    assert math.isnan(association_purity([]))
