"""The detector's score scale on one drive, self-calibrated from the map's established landmarks.

The label policy's score thresholds (``labels.confirm_score``, ``labels.road_confirm_score``,
``labels.passthrough_score``, ``labels.passthrough_backed_score``) are absolute: they suit a
detector whose well-seen cars score about 0.9 at best. Detectors differ: a score that
multiplies a class probability by a centre-ness or an IoU estimate, a model run on a domain it
was not trained on, or a calibrated detector with a cautious top end reach 0.5–0.7 for the same
cars, and thresholds stated for another detector's scores then leave the drive unlabelled
(measured: ``bench/RESULTS.md``).

The drive measures its own scale. A landmark with at least ``labels.min_observations`` inlier
observations is established by geometry alone: association and fusion do not depend on a
global factor on the scores (their weights are relative), so which landmarks are established
is the same for any such factor. The drive's **top score** is the upper quartile of those
landmarks' best inlier scores: what the detector gives the cars it sees well, whatever the
hard ones (occluded, far) and the odd clutter landmark score. Where it is below
``calibration.score_reference``, every threshold of the label policy is multiplied by top
score / ``score_reference``; it is never raised, so a detector whose scores suit the
thresholds labels exactly as before. With fewer than ``calibration.score_scale_landmarks``
(> 0) established landmarks the scale is 1.

The default ``score_reference`` (0.85) sits below the top score the simulated noise models
give on the tuning split, so it leaves those runs as they were (``bench/RESULTS.md``). The
map's intake threshold (``association.score_threshold``) applies before any landmark exists
and is not scaled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapping.labels.id_rows import IdRows
from mapping.map.config import LabelOptions

__all__ = ["BestScores", "Thresholds", "estimate", "thresholds"]


@dataclass(frozen=True)
class Thresholds:
    """The label policy's score thresholds as a drive's score scale applies them."""

    scale: float  # the factor (0, 1] of :func:`estimate`
    confirm: float  # labels.confirm_score × scale
    passthrough: float  # labels.passthrough_score × scale; above 1: pass-through off, unscaled
    passthrough_backed: float | None  # labels.passthrough_backed_score × scale (None: off)
    road_confirm: float | None = None  # labels.road_confirm_score × scale (None: off)


def thresholds(labels: LabelOptions, scale: float = 1.0) -> Thresholds:
    """``labels``' score thresholds at ``scale`` (1.0: as configured)."""
    passthrough = labels.passthrough_score
    if passthrough <= 1.0:  # above 1 it turns passing through off, at any scale
        passthrough *= scale
    backed, road = labels.passthrough_backed_score, labels.road_confirm_score
    return Thresholds(
        scale, labels.confirm_score * scale, passthrough, None if backed is None else backed * scale,
        None if road is None else road * scale,
    )  # fmt: skip


class BestScores(IdRows):
    """The best inlier score of each established landmark, by id (:class:`IdRows` of one
    column): the map updates a landmark's entry as it re-fuses it, and :func:`estimate` reads
    them all without a pass over the map's landmarks."""

    def __init__(self) -> None:
        super().__init__(1)

    def scores(self) -> np.ndarray:
        """(N,) a view of the scores, in no particular order."""
        return self.values()[:, 0]

    def as_dict(self) -> dict[int, float]:
        return dict(zip(self.ids().tolist(), self.scores().tolist(), strict=True))


def estimate(best_scores: np.ndarray, min_landmarks: int, reference: float) -> float:
    """The factor (0, 1] on the label policy's score thresholds (1.0: off, or too few measure it).

    Args:
        best_scores: (N,) the best inlier score of each established landmark (one with at
            least ``labels.min_observations`` inlier observations).
        min_landmarks: established landmarks needed (``calibration.score_scale_landmarks``;
            0: off).
        reference: the top score below which the thresholds are scaled
            (``calibration.score_reference``).
    """
    n = len(best_scores)
    if min_landmarks <= 0 or reference <= 0 or n < min_landmarks:
        return 1.0
    # The upper quartile (linear interpolation, as np.percentile(…, 75)) by one partition.
    pos = 0.75 * (n - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, n - 1)
    part = np.partition(best_scores, (lo, hi))
    top = float(part[lo] + (pos - lo) * (part[hi] - part[lo]))
    return float(min(1.0, max(top, 1e-3) / reference))
