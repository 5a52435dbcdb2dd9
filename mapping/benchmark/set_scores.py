"""The relabel benchmark's figures for each scored set of ground truth.

For every set of :data:`mapping.evaluation.kitti_sets.SETS` (all in view, the headline, then
KITTI easy, moderate and hard): each method's evaluation overall and for static and moving
cars apart (:func:`mapping.benchmark.relabel_benchmark.evaluate_all` at the set's filter),
the share of ground-truth car tracks labelled in at least 90 % of the frames in which they are
in the set, at 2D IoU ≥ 0.5 and ≥ 0.7 (KITTI's car threshold;
:mod:`mapping.evaluation.track_coverage`), and the relabel's missed cars by the map's reason
(:mod:`mapping.benchmark.missed_cars`). Here too are the report's sections of them and what
``results.json`` and ``misses.json`` hold: every set, keyed by :attr:`GroundTruthSet.key
<mapping.evaluation.kitti_sets.GroundTruthSet.key>`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from mapping.benchmark.relabel_benchmark import (
    METHODS,
    SequenceResult,
    equal_recall_lines,
    evaluate_all,
    methods_markdown,
    misses_table,
)
from mapping.evaluation.kitti_sets import SETS, TRUNCATION_LEVEL_FRACTION, GroundTruthSet
from mapping.evaluation.metrics import Difficulty, Evaluation
from mapping.evaluation.track_coverage import (
    MIN_SHARE,
    TrackCoverage,
    frames_labelled,
    track_coverage,
)

__all__ = [
    "GROUPS",
    "TRACK_IOUS",
    "SetScores",
    "misses_json",
    "overview_markdown",
    "results_json",
    "score_sets",
    "set_markdown",
    "sets_note",
    "track_shares",
]

GROUPS = ("all", "static", "moving")
TRACK_IOUS = (0.5, 0.7)  # the track shares' IoU thresholds (0.7: KITTI's for cars)


@dataclass
class SetScores:
    """One scored set's figures over every sequence."""

    gt_set: GroundTruthSet
    table: dict[str, dict[str, Evaluation]]  # method → group → evaluation
    tracks: dict[str, dict[float, dict[str, TrackCoverage]]]  # method → IoU → group → share
    misses: tuple[str, dict]  # the relabel's missed cars: (markdown, JSON), as misses_table


def track_shares(
    results: list[SequenceResult], method: str, difficulty: Difficulty, iou_threshold: float
) -> dict[str, TrackCoverage]:
    """group → coverage of the ground-truth tracks (of every sequence) by ``method``'s labels."""
    counted: dict[str, Counter] = {g: Counter() for g in GROUPS}
    labelled: dict[str, Counter] = {g: Counter() for g in GROUPS}
    for r in results:
        n, hit = frames_labelled(r.frames[method], iou_threshold, difficulty)
        for track in n:
            group = "moving" if track in r.moving_tracks else "static"
            for g in ("all", group):
                counted[g][r.name, track] = n[track]
                labelled[g][r.name, track] = hit[track]
    return {g: track_coverage(counted[g], labelled[g], MIN_SHARE) for g in GROUPS}


def score_sets(
    results: list[SequenceResult], sets: dict[str, GroundTruthSet] = SETS
) -> dict[str, SetScores]:
    """key → the set's figures, for every set of ``sets`` (in its order)."""
    scores = {}
    for key, gt_set in sets.items():
        difficulty = gt_set.difficulty
        tracks = {
            m: {iou: track_shares(results, m, difficulty, iou) for iou in TRACK_IOUS}
            for m in METHODS
        }
        table = evaluate_all(results, difficulty)
        scores[key] = SetScores(gt_set, table, tracks, misses_table(results, key))
    return scores


def overview_markdown(scores: dict[str, SetScores]) -> str:
    """The relabel's headline figures, a row per set (the headline first)."""
    lines = [
        f"Relabel per scored set (tracks: the share of ground-truth car tracks labelled in "
        f"≥ {MIN_SHARE:.0%} of their frames in the set, at IoU ≥ 0.5 / 0.7):",
        "",
        "| set | cars | recall | static R | moving R | precision | static P | moving P | "
        "tracks | tracks @0.5 | tracks @0.7 |",
        "|---|" + "---:|" * 10,
    ]
    for s in scores.values():
        a, st, mv = (s.table["relabel"][g] for g in GROUPS)
        t5, t7 = (s.tracks["relabel"][iou]["all"] for iou in TRACK_IOUS)
        lines.append(
            f"| {s.gt_set.title} | {a.n_gt} | {a.recall:.3f} | {st.recall:.3f} | "
            f"{mv.recall:.3f} | {a.precision:.3f} | {st.precision:.3f} | {mv.precision:.3f} | "
            f"{t5.tracks} | {t5.share:.3f} | {t7.share:.3f} |"
        )
    return "\n".join(lines) + "\n"


def sets_note(scores: dict[str, SetScores]) -> str:
    """What each set holds and how the tracking labels' truncation levels were read."""
    parts = [f"{s.gt_set.title}: {s.gt_set.describe()}" for s in scores.values()]
    by_sets: dict[tuple[str, ...], list[int]] = {}  # the sets a level counts in → the levels
    for level in TRUNCATION_LEVEL_FRACTION:
        titles = tuple(
            s.gt_set.title for s in scores.values() if level <= s.gt_set.difficulty.max_truncated
        )
        by_sets.setdefault(titles, []).append(level)
    levels = "; ".join(
        f"level{'s' if len(lv) > 1 else ''} {', '.join(map(str, lv))} in "
        + ("every set" if len(titles) == len(scores) else ", ".join(titles) or "none")
        for titles, lv in by_sets.items()
    )
    return (
        "Scored sets (type Car; Van, other classes and DontCare ignored): "
        + "; ".join(parts)
        + f". KITTI tracking stores truncation as a level (0, 1, 2), read against the sets' "
        f"fractions as: {levels} (mapping/evaluation/kitti_sets.py).\n"
    )


def set_markdown(s: SetScores, results: list[SequenceResult], low: float, high: float) -> str:
    """One set's section: every method overall and static / moving apart, the track shares,
    single-frame labels at the relabel's recall, and the relabel's missed cars."""
    return "\n".join([
        f"## {s.gt_set.title} ({s.gt_set.describe()})",
        "",
        methods_markdown(s.table),
        _tracks_markdown(s),
        equal_recall_lines(s.table, results, low, high, s.gt_set.difficulty),
        s.misses[0],
    ])  # fmt: skip


def _tracks_markdown(s: SetScores) -> str:
    lines = [
        f"Ground-truth car tracks labelled in ≥ {MIN_SHARE:.0%} of their frames in the set "
        "(share: covered / tracks):",
        "",
        "| method | IoU | all | static | moving |",
        "|---|---:|---:|---:|---:|",
    ]
    for method, by_iou in s.tracks.items():
        for iou, groups in by_iou.items():
            cells = [
                f"{groups[g].share:.3f} ({groups[g].covered}/{groups[g].tracks})" for g in GROUPS
            ]
            lines.append(f"| {method} | {iou} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def results_json(scores: dict[str, SetScores]) -> dict:
    """What results.json holds: the headline set's key (the first of ``scores``), each set's
    definition, evaluations (set → method → group) and track shares (set → method → IoU →
    group), the sets in the order of ``scores``."""
    return {
        "headline": next(iter(scores)),
        "truncation_level_fraction": {str(k): v for k, v in TRUNCATION_LEVEL_FRACTION.items()},
        "track_min_share": MIN_SHARE,
        "sets": {
            key: {
                "title": s.gt_set.title,
                "min_height": s.gt_set.min_height,
                "max_occluded": s.gt_set.max_occluded,
                "max_truncation": s.gt_set.max_truncation,
                "max_truncation_level": int(s.gt_set.difficulty.max_truncated),
            }
            for key, s in scores.items()
        },
        "evaluations": {
            key: {m: {g: e.as_dict() for g, e in ev.items()} for m, ev in s.table.items()}
            for key, s in scores.items()
        },
        "tracks": {key: _tracks_json(s) for key, s in scores.items()},
    }


def _tracks_json(s: SetScores) -> dict:
    """method → IoU (as text) → group → {tracks, covered, share}."""
    return {
        method: {
            str(iou): {g: c.as_dict() for g, c in groups.items()} for iou, groups in by.items()
        }
        for method, by in s.tracks.items()
    }


def misses_json(scores: dict[str, SetScores]) -> dict:
    """What misses.json holds: set → {group: {reason: count}, "evaluated": {group: count}}."""
    return {key: s.misses[1] for key, s in scores.items()}
