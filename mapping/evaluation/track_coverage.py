"""Track coverage: the share of ground-truth tracks labelled in nearly all of their frames.

A person reviewing a drive fixes tracks, not frames: a car labelled in 95 % of its frames
needs a few boxes added, one labelled in half of them a track drawn. So beside per-frame
recall the relabel benchmark reports the share of ground-truth car tracks that are labelled —
matched by :func:`mapping.evaluation.metrics.match_frame` at a 2D IoU threshold — in at least
``min_share`` (90 %) of the frames in which they count (are in the scored set). A track that
counts in no frame is in no share.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass

from mapping.contracts.detections import Detection
from mapping.evaluation.metrics import MODERATE, Difficulty, match_frame

__all__ = ["MIN_SHARE", "TrackCoverage", "frames_labelled", "track_coverage"]

MIN_SHARE = 0.9  # a track is covered when labelled in at least this share of its frames


@dataclass(frozen=True)
class TrackCoverage:
    """How many tracks count, and how many of them are covered."""

    tracks: int  # tracks that count in at least one frame
    covered: int  # of them, labelled in at least min_share of those frames

    @property
    def share(self) -> float:
        """covered / tracks (NaN for no tracks)."""
        return self.covered / self.tracks if self.tracks else float("nan")

    def as_dict(self) -> dict[str, float]:
        return {"tracks": self.tracks, "covered": self.covered, "share": self.share}


def frames_labelled(
    frames: Iterable[tuple[Sequence[Detection], Sequence[Detection]]],
    iou_threshold: float = 0.5,
    difficulty: Difficulty = MODERATE,
    classes: tuple[str, ...] = ("Car",),
) -> tuple[Counter, Counter]:
    """Per ground-truth track: the frames it counts in and the frames it is labelled in.

    Args:
        frames: (predictions, ground truth) per frame of one drive (track ids are per drive).
        iou_threshold, difficulty, classes: as in :func:`mapping.evaluation.metrics.match_frame`.

    Returns:
        (Counter track id → frames it counts in, Counter track id → frames it is matched in).

    Raises:
        ValueError: a ground-truth object that counts has no ``track_id``.
    """
    counted: Counter = Counter()
    labelled: Counter = Counter()
    for preds, gts in frames:
        match = match_frame(preds, gts, iou_threshold, difficulty, classes)
        for j in match.care:
            if gts[j].track_id is None:
                raise ValueError(f"ground truth {gts[j].type} at {gts[j].bbox}: no track_id")
            counted[gts[j].track_id] += 1
        for _, j, _ in match.matches:
            labelled[gts[j].track_id] += 1
    return counted, labelled


def track_coverage(
    counted: Mapping[Hashable, int],
    labelled: Mapping[Hashable, int],
    min_share: float = MIN_SHARE,
) -> TrackCoverage:
    """The tracks of ``counted`` labelled in at least ``min_share`` of the frames they count in
    (``labelled[t] ≥ min_share · counted[t]``, to 1e-9: 9 of 10 frames is 90 %)."""
    if not 0.0 <= min_share <= 1.0:
        raise ValueError(f"min_share: expected in [0, 1], got {min_share}")
    tracks = [t for t, n in counted.items() if n > 0]
    covered = sum(labelled.get(t, 0) >= min_share * counted[t] - 1e-9 for t in tracks)
    return TrackCoverage(len(tracks), int(covered))
