"""Why the relabel missed ground-truth cars: each missed car of a frame, by the map's own account.

For every car of a scored set (:data:`mapping.evaluation.kitti_sets.SETS`: the matches passed
in say which cars count) that no label of its frame matches, the relabel benchmark asks what
the map did about it:

* **never detected** — the detector never reported the car in the drive (no detection
  matched its track);
* **never taken in** — it was detected, but no detection of it reached the map's intake
  (``association.score_threshold``, its classes, its range);
* otherwise the landmark that holds the car's detection nearest in time to the frame, and
  what became of that landmark in the frame's labels (:data:`mapping.labels.labeling.FATES`): not
  in view, hidden, truncated, one of the support step's refusals
  (:data:`mapping.labels.support.REFUSALS`: young, unconfirmed, motion not ruled out, …), a
  suppressed duplicate — or labelled, but with a box that misses the car (2D IoU below the
  evaluation's 0.5).

The counts say which of the map's rules cost recall on a detector, which is where its settings
(``--config``) can be tried, on a development split.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

from mapping.contracts.detections import Detection
from mapping.evaluation import metrics
from mapping.labels.labeling import LABELLED, NOT_IN_VIEW

__all__ = ["NEVER_DETECTED", "NEVER_TAKEN_IN", "OFF_TARGET", "missed_cars", "misses_markdown"]

NEVER_DETECTED = "never detected"
NEVER_TAKEN_IN = "never taken in (below the map's intake)"
OFF_TARGET = "labelled, but its box misses the car (IoU < 0.5)"


def missed_cars(
    detections: Sequence[Sequence[Detection]],
    assignments: Sequence[Sequence[int | None]],
    gt: dict[int, list[Detection]],
    matches: Sequence[metrics.FrameMatch],
    fates: Sequence[dict[int, str]],
    moving: set[int],
) -> tuple[Counter, Counter]:
    """(missed cars, evaluated cars), each counted by (group, reason) and by group.

    Args:
        detections: per frame, the detections the map was given, each with the ground-truth
            track it came from in ``extra["gt_track_id"]`` (None: no car).
        assignments: per frame, the landmark of each detection (None: not taken in), after
            the drive (:meth:`mapping.landmark_map.LandmarkMap.assignments`).
        gt: the ground truth by frame.
        matches: per frame, the relabel's labels matched to that frame's ground truth
            (:func:`mapping.evaluation.metrics.match_frame`).
        fates: per frame, what became of each landmark near it (``labels_for_frame(fates=)``).
        moving: the ground-truth tracks that move (the "moving" group; the others "static").

    Returns:
        (Counter of (group, reason) over the missed cars, Counter of group over the evaluated
        cars).
    """
    seen: dict[int, list[tuple[int, int | None]]] = {}  # track → (frame, landmark) of each
    for k, (dets, ids) in enumerate(zip(detections, assignments, strict=True)):
        for d, lid in zip(dets, ids, strict=True):
            track = d.extra.get("gt_track_id")
            if track is not None:
                seen.setdefault(track, []).append((k, lid))
    missed: Counter = Counter()
    care: Counter = Counter()
    for k, match in enumerate(matches):
        gts = gt.get(k, [])
        for j in match.care:
            care["moving" if gts[j].track_id in moving else "static"] += 1
        for j in match.missed:
            track = gts[j].track_id
            group = "moving" if track in moving else "static"
            missed[group, _reason(track, k, seen, fates[k])] += 1
    return missed, care


def _reason(
    track: int | None,
    k: int,
    seen: dict[int, list[tuple[int, int | None]]],
    fates: dict[int, str],
) -> str:
    sightings = [] if track is None else seen.get(track, [])
    if not sightings:
        return NEVER_DETECTED
    taken = [(frame, lid) for frame, lid in sightings if lid is not None]
    if not taken:
        return NEVER_TAKEN_IN
    _, lid = min(taken, key=lambda s: (abs(s[0] - k), s[0]))
    fate = fates.get(lid, NOT_IN_VIEW)
    return OFF_TARGET if fate == LABELLED else fate


def misses_markdown(missed: Counter, care: Counter) -> str:
    """A table of the missed cars by reason: count and share of the group's evaluated cars."""
    reasons = sorted({r for _, r in missed}, key=lambda r: -sum(missed[g, r] for g in care))
    lines = [
        "Missed cars by the map's reason (share of the group's evaluated cars):",
        "",
        "| reason | static | moving |",
        "|---|---:|---:|",
    ]
    for reason in reasons:
        cells = [
            f"{missed[g, reason]} ({missed[g, reason] / care[g]:.3f})" if care[g] else "0"
            for g in ("static", "moving")
        ]
        lines.append(f"| {reason} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"
