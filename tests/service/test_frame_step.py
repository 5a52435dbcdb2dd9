"""The per-frame step's check (service.frame_step.check_frame): what it refuses, and the
request hash that tells an identical retry (a replay) from a different frame."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.contracts.detections import Detection
from mapping.geometry.camera import Camera
from service.errors import InvalidInput
from service.frame_step import Detected, FrameInput, FrameStep, check_frame

P = np.array([[721.5, 0, 609.6, 44.9], [0, 721.5, 172.9, 0.2], [0, 0, 1, 0.003]])
CAMERA = Camera(P, 1242, 375)
DETECTIONS = [
    Detection("Car", 0.0, 0, 0.25, (100.0, 150.0, 200.5, 220.0), (1.5, 1.6, 3.9),
              (1.0, 1.6, 20.0), 0.3, 0.9),
    Detection("Van", 0.5, 2, -1.0, (10.0, 20.0, 30.0, 40.0), (2.0, 1.8, 5.0),
              (-3.0, 1.5, 30.0), 3.0, None, 0.7, None),
]  # fmt: skip


def _frame(**changes) -> FrameInput:
    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 3.5)
    fields = {"index": 7, "timestamp": 0.7, "T_world_cam": T.ravel().tolist(), "image": None,
              "detections": DETECTIONS} | changes  # fmt: skip
    return FrameInput(**fields)


def test_the_request_hash_of_a_frame_is_the_one_stored_before():
    """Stored frames keep the hash their request had: a retry after an upgrade must still be
    a replay, not a 409. The value was computed by the code that first stored such frames."""
    checked = check_frame(_frame(), CAMERA)
    assert checked.request_hash == (
        "933e46e9746affc8a39cde020704ce02186a067c12022f85a5439ed81d62c1d9"
    )
    changed = [*DETECTIONS[:1], DETECTIONS[1].with_(score=0.5)]
    assert check_frame(_frame(detections=changed), CAMERA).request_hash != checked.request_hash
    assert check_frame(_frame(timestamp=0.8), CAMERA).request_hash != checked.request_hash


def test_the_row_stores_the_detections_the_map_was_given():
    checked = check_frame(_frame(), CAMERA)
    row = FrameStep.row("s", checked, Detected(checked.detections, "precomputed"))
    assert row.detections == [d.as_dict() for d in DETECTIONS]
    other = [DETECTIONS[0].with_(score=0.2)]  # e.g. a model's, on a re-run
    row = FrameStep.row("s", checked, Detected(other, "model", "v1"))
    assert row.detections == [other[0].as_dict()]


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"index": -1}, "index"),
        ({"timestamp": float("nan")}, "timestamp"),
        ({"T_world_cam": [1.0] * 16}, "T_world_cam"),
        ({"detections": [DETECTIONS[0].with_(alpha=float("inf"))]}, "detections[0]"),
        ({"detections": None}, "image"),
    ],
)
def test_a_bad_frame_is_refused_naming_its_field(changes, field):
    with pytest.raises(InvalidInput) as refused:
        check_frame(_frame(**changes), CAMERA)
    assert refused.value.field == field
