"""Consumers choose the labels' difficulty: KITTI's levels on the labels' own fields."""

from __future__ import annotations

import pytest

from mapping.contracts.detections import Detection
from mapping.labels.difficulty import DIFFICULTIES, check_difficulty, select


def _label(height: float, occluded: int, truncated: float) -> Detection:
    return Detection(bbox=(10.0, 10.0, 60.0, 10.0 + height), occluded=occluded,
                     truncated=truncated, score=0.9)  # fmt: skip


@pytest.mark.parametrize(
    ("label", "levels"),
    [
        (_label(40, 0, 0.15), {"easy", "moderate", "hard", "all"}),  # on every boundary
        (_label(39.9, 0, 0.0), {"moderate", "hard", "all"}),
        (_label(25, 1, 0.30), {"moderate", "hard", "all"}),
        (_label(25, 2, 0.0), {"hard", "all"}),
        (_label(30, 0, 0.31), {"hard", "all"}),
        (_label(30, 0, 0.51), {"all"}),  # cut by the image border: the map still labels it
        (_label(24.9, 0, 0.0), {"all"}),
    ],
)
def test_each_level_takes_the_labels_within_the_devkit_limits(label, levels):
    assert {name for name in DIFFICULTIES if select([label], name)} == levels


def test_select_keeps_the_order_and_all_keeps_everything():
    labels = [_label(50, 0, 0.0), _label(30, 2, 0.9), _label(45, 0, 0.1)]
    assert select(labels, "easy") == [labels[0], labels[2]]
    assert select(labels) == labels and select([], "hard") == []


def test_an_unknown_level_is_named():
    with pytest.raises(ValueError, match="difficulty: expected one of easy, moderate, hard, all"):
        check_difficulty("extreme")
