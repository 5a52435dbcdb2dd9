"""The sets of KITTI tracking ground truth that the relabel benchmark scores, and how tracking
labels' truncation levels are read against the KITTI devkit's fractional limits.

A labelling user needs every car in view, parked cars cut by the image border and cars behind
other cars included, so the headline set is **all in view** (box height ≥ 25 px, occlusion
≤ 2, any truncation). Beside it, the KITTI object devkit's **easy**, **moderate** and **hard**
(minimum box height 40 / 25 / 25 px, maximum occlusion 0 / 1 / 2, maximum truncation
0.15 / 0.30 / 0.50). Each set is of cars only; other classes (Van, …) and DontCare regions are
ignored by the matching (:mod:`mapping.evaluation.metrics`), as are cars outside the set.

Truncation. KITTI tracking labels store it as a level (0, 1, 2), not as the object benchmark's
fraction of the object outside the image; :func:`mapping.contracts.kitti.read_tracking_labels`
keeps the level as the file has it. :data:`TRUNCATION_LEVEL_FRACTION` says, per level, the
largest fraction a car of that level can have, and a set admits the levels whose fraction is
within its limit (:func:`max_truncation_level`): level 0 (within the image, at most 0.15) in
every set, levels 1 and 2 (truncated: beyond 0.5, hard's limit) in all in view only — as the
KITTI tracking devkit, which scores truncation level 0 only (the levels' fractions as
measured on 0000–0010: ``bench/RESULTS.md``). :data:`mapping.evaluation.metrics.MODERATE`, the
set the benchmark scored before (its 0.5 compared with the levels as if they were fractions),
admits on tracking labels exactly the cars :data:`HARD` does.
"""

from __future__ import annotations

from dataclasses import dataclass

from mapping.evaluation.metrics import Difficulty

__all__ = [
    "ALL_IN_VIEW",
    "EASY",
    "HARD",
    "HEADLINE",
    "MODERATE",
    "SETS",
    "TRUNCATION_LEVEL_FRACTION",
    "GroundTruthSet",
    "max_truncation_level",
]

# KITTI tracking truncation level → the largest fraction of the car outside the image it holds.
TRUNCATION_LEVEL_FRACTION: dict[int, float] = {
    0: 0.15,  # within the image (what the devkit's easy admits)
    1: 1.0,  # truncated by the image border: beyond 0.5 in 98 % of KITTI's cars
    2: 1.0,  # largely truncated
}


def max_truncation_level(max_fraction: float) -> int:
    """The highest tracking truncation level whose cars are all within ``max_fraction``.

    Args:
        max_fraction: a limit on the truncation fraction, [0.15, 1] (1: any truncation).

    Raises:
        ValueError: ``max_fraction`` is below level 0's 0.15 (no level fits within it).
    """
    levels = [lv for lv, most in sorted(TRUNCATION_LEVEL_FRACTION.items()) if most <= max_fraction]
    if not levels:
        raise ValueError(
            f"max_fraction: expected ≥ {TRUNCATION_LEVEL_FRACTION[0]} (level 0's), got "
            f"{max_fraction}"
        )
    return max(levels)


@dataclass(frozen=True)
class GroundTruthSet:
    """One set of KITTI tracking cars to score, by the devkit's limits."""

    key: str  # its key in results.json and misses.json
    title: str  # its name in the report
    min_height: float  # minimum 2D box height, pixels
    max_occluded: int  # maximum KITTI occlusion level (0..3)
    max_truncation: float  # maximum truncation fraction (1: any)

    @property
    def difficulty(self) -> Difficulty:
        """The set as a filter on tracking labels (truncation limit as a level)."""
        level = max_truncation_level(self.max_truncation)
        return Difficulty(self.min_height, self.max_occluded, float(level))

    def describe(self) -> str:
        """``box ≥ 25 px, occlusion ≤ 2, any truncation`` and the like."""
        level = max_truncation_level(self.max_truncation)
        levels = f"level {level}" if level == 0 else f"levels ≤ {level}"
        truncation = (
            "any truncation"
            if level == max(TRUNCATION_LEVEL_FRACTION)
            else f"truncation ≤ {self.max_truncation:.2f} ({levels})"
        )
        return f"box ≥ {self.min_height:.0f} px, occlusion ≤ {self.max_occluded}, {truncation}"


ALL_IN_VIEW = GroundTruthSet("all_in_view", "all in view", 25.0, 2, 1.0)
EASY = GroundTruthSet("easy", "KITTI easy", 40.0, 0, 0.15)
MODERATE = GroundTruthSet("moderate", "KITTI moderate", 25.0, 1, 0.30)
HARD = GroundTruthSet("hard", "KITTI hard", 25.0, 2, 0.50)
# Every set, the headline first.
SETS: dict[str, GroundTruthSet] = {s.key: s for s in (ALL_IN_VIEW, EASY, MODERATE, HARD)}
HEADLINE = ALL_IN_VIEW.key  # what the report leads with and a user tunes on
