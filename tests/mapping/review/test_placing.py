"""A frame's labels finished (mapping.review.placing): a person's box is dropped only where
nearer boxes cover it wholly, whatever the machine's own ``labels.hide_coverage``."""

from __future__ import annotations

from mapping.contracts.detections import Detection
from mapping.map.config import MapConfig
from mapping.review.placing import finish


def _label(box, depth, origin, track):
    extra = {"origin": origin, "corrections": [] if origin == "machine" else ["c000001"]}
    return Detection(bbox=box, location=(0.0, 1.6, depth), track_id=track, extra=extra)


def test_a_persons_box_is_dropped_only_where_it_is_wholly_covered():
    config = MapConfig().updated({"labels": {"hide_coverage": 0.6}})
    near = _label((8.0, 0.0, 400.0, 100.0), 5.0, "machine", 1)
    sliver = _label((0.0, 5.0, 271.0, 90.0), 9.0, "human", 2)  # 8 px of it in view
    hidden = _label((20.0, 10.0, 200.0, 80.0), 9.0, "interpolated", 3)  # wholly behind
    out = {d.track_id: d for d in finish(config, [sliver, near, hidden])}
    assert set(out) == {1, 2}
    assert out[2].occluded == 2 and out[1].occluded == 0
    assert [d.track_id for d in finish(config, [sliver, near])] == [1, 2]  # nearest first
