"""The benchmark's figures per scored set, on hand-made drives."""

from __future__ import annotations

from collections import Counter

from mapping.benchmark.missed_cars import NEVER_DETECTED
from mapping.benchmark.relabel_benchmark import METHODS, SequenceResult, misses_table
from mapping.benchmark.set_scores import (
    misses_json,
    overview_markdown,
    results_json,
    score_sets,
    sets_note,
    track_shares,
)
from mapping.contracts.detections import Detection
from mapping.evaluation.kitti_sets import HARD, SETS

BOX = (100.0, 100.0, 200.0, 200.0)


def car(track: int, truncated: float = 0.0) -> Detection:
    return Detection(type="Car", bbox=BOX, track_id=track, truncated=truncated)


def sequence(
    name: str, labelled: int, moving: set[int], truncated_from: int = 10
) -> SequenceResult:
    """Track 7 in 10 frames, truncated (level 1) from frame ``truncated_from`` on, labelled
    in the first ``labelled``; every method labels alike. Its misses: one never-detected
    static car per set."""
    frames = [
        ([car(-1)] if k < labelled else [], [car(7, 1.0 if k >= truncated_from else 0.0)])
        for k in range(10)
    ]
    misses = (Counter({("static", NEVER_DETECTED): 1}), Counter({"static": 1}))
    return SequenceResult(
        name, {m: frames for m in METHODS}, moving, [], [], 0.0, 10, 1,
        set_misses=dict.fromkeys(SETS, misses),
    )  # fmt: skip


def test_track_shares_keep_each_sequences_tracks_apart_and_split_by_motion():
    """Track 7 of sequence A (parked, 9 of 10 frames labelled) and track 7 of sequence B
    (moving, 8 of 10) are two tracks."""
    results = [sequence("A", 9, set()), sequence("B", 8, {7})]
    shares = track_shares(results, "relabel", HARD.difficulty, 0.5)
    assert (shares["all"].tracks, shares["all"].covered) == (2, 1)
    assert shares["static"].share == 1.0 and shares["moving"].share == 0.0


def test_every_set_is_scored_the_headline_first():
    """Truncated from frame 5 on: in all in view 5 of 10 frames labelled; in the KITTI sets
    (level 0 only) the track counts in frames 0-4, all labelled."""
    results = [sequence("A", 5, set(), truncated_from=5)]
    scores = score_sets(results)
    assert list(scores) == list(SETS)
    assert scores["all_in_view"].table["relabel"]["all"].recall == 0.5
    assert scores["hard"].table["relabel"]["all"].recall == 1.0
    assert scores["all_in_view"].tracks["relabel"][0.5]["all"].covered == 0
    assert scores["easy"].tracks["relabel"][0.7]["all"].covered == 1
    overview = overview_markdown(scores).splitlines()
    rows = [
        line.split(" | ")[0] for line in overview if line.startswith("| ") and "---" not in line
    ]
    assert rows == ["| set", "| all in view", "| KITTI easy", "| KITTI moderate", "| KITTI hard"]
    assert "levels 1, 2 in all in view" in sets_note(scores)


def test_results_and_misses_json_hold_every_set():
    results = [sequence("A", 9, set())]
    scores = score_sets(results)
    data = results_json(scores)
    assert data["headline"] == "all_in_view" and list(data["sets"]) == list(SETS)
    assert data["sets"]["all_in_view"]["max_truncation_level"] == 2
    assert data["evaluations"]["easy"]["relabel"]["moving"]["n_gt"] == 0
    assert data["tracks"]["hard"]["relabel"]["0.7"]["static"] == {
        "tracks": 1,
        "covered": 1,
        "share": 1.0,
    }
    misses = misses_json(scores)
    assert list(misses) == list(SETS)
    assert misses["moderate"] == misses_table(results, "moderate")[1]
    assert misses["moderate"] == {"evaluated": {"static": 1}, "static": {NEVER_DETECTED: 1}}
