"""The scored sets of KITTI tracking cars, boundaries and truncation levels included."""

from __future__ import annotations

import itertools

import pytest

from mapping.contracts.detections import Detection
from mapping.evaluation import metrics
from mapping.evaluation.kitti_sets import (
    ALL_IN_VIEW,
    EASY,
    HARD,
    HEADLINE,
    MODERATE,
    SETS,
    max_truncation_level,
)


def car(height: float, occluded: int = 0, truncated: float = 0.0, type_: str = "Car"):
    """A tracking label whose 2D box is ``height`` pixels tall (``truncated``: the level)."""
    return Detection(
        type=type_,
        bbox=(100.0, 150.0, 160.0, 150.0 + height),
        occluded=occluded,
        truncated=truncated,
        track_id=1,
    )


@pytest.mark.parametrize(
    ("gt", "sets"),
    [
        (car(40.0), {"all_in_view", "easy", "moderate", "hard"}),
        (car(39.9), {"all_in_view", "moderate", "hard"}),
        (car(25.0), {"all_in_view", "moderate", "hard"}),
        (car(24.9), set()),
        (car(40.0, occluded=1), {"all_in_view", "moderate", "hard"}),
        (car(40.0, occluded=2), {"all_in_view", "hard"}),
        (car(40.0, occluded=3), set()),  # occlusion unknown
        (car(40.0, truncated=1.0), {"all_in_view"}),
        (car(40.0, truncated=2.0), {"all_in_view"}),
        (car(25.0, occluded=2, truncated=2.0), {"all_in_view"}),
        (car(24.9, occluded=0, truncated=1.0), set()),
    ],
)
def test_each_set_admits_the_cars_of_its_limits(gt, sets):
    assert {key for key, s in SETS.items() if s.difficulty.admits(gt)} == sets


def test_the_headline_is_all_in_view_and_comes_first():
    assert HEADLINE == ALL_IN_VIEW.key == next(iter(SETS))
    assert list(SETS) == ["all_in_view", "easy", "moderate", "hard"]


def test_the_devkit_limits_as_fractions_and_as_levels():
    assert [(s.min_height, s.max_occluded, s.max_truncation) for s in (EASY, MODERATE, HARD)] == [
        (40.0, 0, 0.15),
        (25.0, 1, 0.30),
        (25.0, 2, 0.50),
    ]
    assert [max_truncation_level(f) for f in (0.15, 0.30, 0.50, 0.99, 1.0)] == [0, 0, 0, 0, 2]
    assert [s.difficulty.max_truncated for s in SETS.values()] == [2.0, 0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match=r"expected ≥ 0\.15"):
        max_truncation_level(0.1)


def test_the_former_set_is_hard_on_tracking_labels():
    """metrics.MODERATE (truncation ≤ 0.5 compared with the levels) admits what HARD does."""
    for height, occluded, level in itertools.product((24.9, 25.0, 40.0), range(4), range(3)):
        gt = car(height, occluded, float(level))
        assert metrics.MODERATE.admits(gt) == HARD.difficulty.admits(gt), (height, occluded, level)


def test_other_classes_and_dontcare_are_ignored_by_every_set():
    preds = [car(40.0), car(40.0).with_(bbox=(300.0, 150.0, 360.0, 190.0))]
    gts = [car(40.0, type_="Van"), car(40.0, truncated=-1.0, type_="DontCare")]
    gts[1] = gts[1].with_(bbox=(300.0, 150.0, 360.0, 190.0), track_id=-1)
    for s in SETS.values():
        m = metrics.match_frame(preds, gts, difficulty=s.difficulty)
        assert m.care == [] and m.false_positives == [] and sorted(m.ignored) == [0, 1]


def test_describe_names_the_limits():
    assert ALL_IN_VIEW.describe() == "box ≥ 25 px, occlusion ≤ 2, any truncation"
    assert EASY.describe() == "box ≥ 40 px, occlusion ≤ 0, truncation ≤ 0.15 (level 0)"
