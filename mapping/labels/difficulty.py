"""Which labels a consumer takes: KITTI's difficulty levels applied to map labels.

Every label carries KITTI's ``truncated`` (the fraction of its projected 3D box outside the
image) and ``occluded`` (0–2, from the map's coverage by nearer landmarks,
:func:`mapping.geometry.reprojection.occlusion_level`), so the map labels every car it knows to
be there and the consumer chooses how hard a car it wants. The levels are the KITTI object
devkit's (minimum box height 40 / 25 / 25 px, maximum occlusion 0 / 1 / 2, maximum truncation
0.15 / 0.30 / 0.50); ``all`` takes every label.
"""

from __future__ import annotations

from collections.abc import Sequence

from mapping.contracts.detections import Detection
from mapping.evaluation.metrics import Difficulty

__all__ = ["DIFFICULTIES", "check_difficulty", "select"]

DIFFICULTIES: dict[str, Difficulty | None] = {
    "easy": Difficulty(min_height=40.0, max_occluded=0, max_truncated=0.15),
    "moderate": Difficulty(min_height=25.0, max_occluded=1, max_truncated=0.30),
    "hard": Difficulty(min_height=25.0, max_occluded=2, max_truncated=0.50),
    "all": None,
}


def check_difficulty(name: str) -> str:
    """``name`` itself when it is one of :data:`DIFFICULTIES`.

    Raises:
        ValueError: naming the levels there are.
    """
    if name not in DIFFICULTIES:
        raise ValueError(f"difficulty: expected one of {', '.join(DIFFICULTIES)}, got {name!r}")
    return name


def select(labels: Sequence[Detection], difficulty: str = "all") -> list[Detection]:
    """The labels within ``difficulty`` (a name of :data:`DIFFICULTIES`), in their order."""
    level = DIFFICULTIES[check_difficulty(difficulty)]
    return list(labels) if level is None else [d for d in labels if level.admits(d)]
