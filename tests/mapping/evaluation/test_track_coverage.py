"""Track coverage on hand-made drives: 9 of 10 frames counts, 8 of 10 does not."""

from __future__ import annotations

import math

import pytest

from mapping.contracts.detections import Detection
from mapping.evaluation.kitti_sets import ALL_IN_VIEW, EASY
from mapping.evaluation.track_coverage import TrackCoverage, frames_labelled, track_coverage

BOX = (100.0, 100.0, 200.0, 200.0)
# IoU with BOX: 0.6 (a label shifted by 25 px), between KITTI's 0.5 and 0.7.
SHIFTED = (125.0, 100.0, 225.0, 200.0)


def gt(track: int, box=BOX, truncated: float = 0.0) -> Detection:
    return Detection(type="Car", bbox=box, track_id=track, truncated=truncated)


def label(box=BOX) -> Detection:
    return Detection(type="Car", bbox=box, score=0.9)


def drive(labelled_frames: set[int], box=BOX, n: int = 10):
    """Track 1 in ``n`` frames; frame k labelled (at ``box``) when in ``labelled_frames``."""
    return [([label(box)] if k in labelled_frames else [], [gt(1)]) for k in range(n)]


def coverage(frames, iou: float = 0.5, difficulty=ALL_IN_VIEW.difficulty) -> TrackCoverage:
    return track_coverage(*frames_labelled(frames, iou, difficulty))


def test_iou_of_the_shifted_label_lies_between_the_thresholds():
    assert SHIFTED[0] - BOX[0] == 25.0  # intersection 75 × 100, union 125 × 100: IoU 0.6


def test_a_track_labelled_in_9_of_10_frames_is_covered_in_8_of_10_not():
    assert coverage(drive(set(range(9)))) == TrackCoverage(tracks=1, covered=1)
    assert coverage(drive(set(range(8)))) == TrackCoverage(tracks=1, covered=0)
    assert coverage(drive(set(range(10)))).share == 1.0


def test_iou_05_and_07_differ_on_a_loose_label():
    frames = drive(set(range(10)), box=SHIFTED)
    assert coverage(frames, iou=0.5).covered == 1
    assert coverage(frames, iou=0.7).covered == 0


def test_only_the_frames_in_the_set_count():
    """Frames where the car is truncated (level 1) are outside easy: unlabelled there, it is
    covered in easy (all of its frames there labelled) but in all in view only while it is
    labelled in 9 of its 10 frames."""
    frames = drive(set(range(9)))
    frames[9] = ([], [gt(1, truncated=1.0)])
    counted, labelled = frames_labelled(frames, 0.5, EASY.difficulty)
    assert counted[1] == 9 and labelled[1] == 9
    assert coverage(frames, difficulty=EASY.difficulty) == TrackCoverage(1, 1)
    assert coverage(frames) == TrackCoverage(1, 1)
    frames[8] = ([], [gt(1, truncated=1.0)])
    assert coverage(frames, difficulty=EASY.difficulty) == TrackCoverage(1, 1)
    assert coverage(frames) == TrackCoverage(1, 0)


def test_tracks_outside_the_set_are_in_no_share_and_no_tracks_give_nan():
    small = [([], [gt(2, box=(0.0, 0.0, 30.0, 20.0))])]  # 20 px: in no set
    result = coverage(small)
    assert result == TrackCoverage(0, 0) and math.isnan(result.share)
    assert result.as_dict()["tracks"] == 0


def test_tracks_are_counted_apart():
    frames = [([label()], [gt(1), gt(2, (300.0, 100.0, 400.0, 200.0))]) for _ in range(10)]
    assert coverage(frames) == TrackCoverage(tracks=2, covered=1)


def test_ground_truth_without_track_id_and_a_bad_share_are_refused():
    with pytest.raises(ValueError, match="no track_id"):
        frames_labelled([([], [Detection(type="Car", bbox=BOX)])])
    with pytest.raises(ValueError, match="min_share"):
        track_coverage({1: 1}, {1: 1}, min_share=1.5)
