"""One wire form of a detection, in and out: what the service answers, posted back as the
fleet's detections, validates and gives the same detections (and labels)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mapping.contracts.detections import UNKNOWN_ALPHA, WIRE_FIELDS, Detection
from service.client import Client
from service.config import Settings
from service.main import create_app, openapi_json
from service.schemas import DetectionWire, FrameMeta, LabelOut
from tests.service.conftest import CAMERA_JSON, HEIGHT, WIDTH, image_bytes, synthetic_stream
from tests.service.test_api import error_of, new_session, post_frame

REF = "#/components/schemas/DetectionWire"

# What the service itself produces at the edges of the input bounds: a decoded box clipped
# to the image, a σ that overflowed (answered null), an unvouched label heading (alpha −10),
# no score, a score of exactly 0 or 1.
EDGE_CASES = [
    Detection("Car", 0.0, 0, 0.3, (0.0, 0.0, WIDTH - 1.0, HEIGHT - 1.0), (1.5, 1.6, 3.9),
              (0.5, 1.6, 12.0), 0.4, score=1.0, sigma_depth=0.7, sigma_alpha=math.pi),
    Detection("Van", 0.25, 3, -math.pi, (WIDTH - 1.0, 10.0, WIDTH - 1.0, 40.0), (2.0, 1.8, 5.0),
              (-3.0, 1.5, 30.0), math.pi, score=0.0, sigma_depth=math.inf, sigma_alpha=None),
    Detection("Car", 1.0, 1, UNKNOWN_ALPHA, (5.5, 6.5, 50.25, 60.75), (1.4, 1.6, 4.2),
              (2.0, 1.7, 8.0), -2.5, score=None, sigma_depth=None, sigma_alpha=1e-9),
]  # fmt: skip


def _finite(d: Detection) -> Detection:
    """``d`` as the wire carries it: non-finite σ and score are null."""
    fix = {k: None for k in ("score", "sigma_depth", "sigma_alpha")
           if getattr(d, k) is not None and not math.isfinite(getattr(d, k))}  # fmt: skip
    return d.with_(**fix)


@pytest.mark.parametrize("det", EDGE_CASES)
def test_an_answered_detection_validates_as_input_and_is_the_same(det):
    wire = json.loads(DetectionWire.of(det).model_dump_json())
    meta = FrameMeta.model_validate_json(
        json.dumps({"index": 0, "T_world_cam": np.eye(4).ravel().tolist(), "detections": [wire]})
    )
    assert meta.detections[0].to_detection() == _finite(det)
    label = json.loads(LabelOut.of(det.with_(track_id=7, extra={"n": 1.5})).model_dump_json())
    keys = ("track_id", "origin", "corrections", "extra")
    assert {k: label.pop(k) for k in keys} == {
        "track_id": 7, "origin": "machine", "corrections": [], "extra": {"n": 1.5}}  # fmt: skip
    assert label == wire  # a label is a detection plus its landmark id, origin and extra


def test_one_schema_for_a_detection_in_both_directions():
    schemas = create_app(Settings(api_keys="")).openapi()["components"]["schemas"]
    assert schemas == json.loads(openapi_json())["components"]["schemas"]
    assert not {"DetectionIn", "DetectionOut"} & set(schemas)
    meta = schemas["FrameMeta"]["properties"]["detections"]["anyOf"][0]
    assert meta["items"] == {"$ref": REF}  # the upload's ``meta`` …
    for answer in ("FrameOut", "FrameInfo"):  # … and the answers
        assert schemas[answer]["properties"]["detections"]["items"] == {"$ref": REF}
    body = schemas["FrameUpload"]["properties"]["meta"]
    assert body["contentSchema"] == {"$ref": "#/components/schemas/FrameMeta"}
    assert body["contentMediaType"] == "application/json"
    wire, label = schemas["DetectionWire"], schemas["LabelOut"]
    assert list(label["properties"]) == [*wire["properties"], "track_id", "origin", "corrections",
                                         "extra"]  # fmt: skip
    assert {k: label["properties"][k] for k in wire["properties"]} == wire["properties"]
    assert schemas["LabelsOut"]["properties"]["labels"]["items"] == {
        "$ref": "#/components/schemas/LabelOut"
    }


def test_input_bounds_still_name_the_field(client_a):
    sid = new_session(client_a)
    bad = {"alpha": 0, "bbox": [5, 0, 1, 1], "dims": [1, 1, 1], "location": [0, 0, 5],
           "rotation_y": 0, "score": 1.5}  # fmt: skip
    r = post_frame(client_a, sid, 0, np.eye(4), detections=[bad])
    assert r.status_code == 422 and error_of(r)["field"] == "meta.detections.0.score"
    r = post_frame(client_a, sid, 0, np.eye(4), detections=[{**bad, "score": 0.5}])
    assert r.status_code == 422 and error_of(r)["field"] == "meta.detections.0"  # x1 > x2
    assert "bbox" in error_of(r)["message"]
    behind = {**bad, "score": 0.5, "bbox": [0, 0, 1, 1], "location": [0, 1.6, -10]}
    r = post_frame(client_a, sid, 0, np.eye(4), detections=[behind])
    assert r.status_code == 422 and error_of(r)["field"] == "meta.detections.0"  # behind
    assert "location" in error_of(r)["message"]


def test_the_models_detections_posted_back_give_the_same_detections(client_a, rng):
    sid = new_session(client_a, score_threshold=0.0)
    first = post_frame(client_a, sid, 0, np.eye(4), image=image_bytes(rng))
    assert first.status_code == 200, first.text
    detections = first.json()["detections"]
    assert detections and first.json()["source"] == "model"
    other = new_session(client_a)
    again = post_frame(client_a, other, 0, np.eye(4), detections=detections)
    assert again.status_code == 200, again.text
    assert again.json()["source"] == "precomputed" and again.json()["detections"] == detections
    stored = client_a.get(f"/v1/sessions/{sid}/frames/0").json()["detections"]
    assert stored == detections


def test_a_streams_answers_posted_back_give_the_same_detections_and_labels(server, camera):
    """Session A takes the fleet's detections (with σ); A's answers, frame by frame, go to
    session B as its fleet detections (through the client, as answered): B answers the same
    detections and the same labels."""
    stream = synthetic_stream(camera, 10)
    rng = np.random.default_rng(0)
    client = Client(server.url, api_key="key-a")
    a = client.create_session(camera=CAMERA_JSON)["id"]
    b = client.create_session(camera=CAMERA_JSON)["id"]
    for k in range(10):
        dets = [d.with_(sigma_depth=float(rng.uniform(0.1, 2.0)), sigma_alpha=0.2)
                for d in stream.detections[k]]  # fmt: skip
        wire = [json.loads(DetectionWire.of(d).model_dump_json()) for d in dets]
        answer = client.add_frame(a, k, stream.poses[k], detections=wire)
        assert answer["detections"] == wire
        back = client.add_frame(b, k, stream.poses[k], detections=answer["detections"])
        assert back["detections"] == answer["detections"]
        assert back["labels"] == answer["labels"]
    labels_a = [client.labels(a, k)["labels"] for k in range(10)]
    labels_b = [client.labels(b, k)["labels"] for k in range(10)]
    assert labels_a == labels_b and any(labels_a)
    assert client.frame(b, 3)["T_world_cam"] == np.ravel(stream.poses[3]).tolist()


@pytest.mark.parametrize("det", EDGE_CASES)
def test_the_three_uses_of_the_wire_form_agree(det, tmp_path, camera):
    """The service's DetectionWire, the record's stored form and the trainer's uploads all
    derive from Detection.as_wire / from_wire (WIRE_FIELDS): the same fields, the same
    values, and each reads back the same detection."""
    from trainer import selftrain

    assert tuple(DetectionWire.model_fields) == WIRE_FIELDS
    wire = det.as_wire()
    assert DetectionWire.of(det).model_dump() == wire == json.loads(json.dumps(wire))
    assert DetectionWire.model_validate(wire).to_detection() == _finite(det)
    stored = _finite(det).as_dict()
    assert {k: stored[k] for k in WIRE_FIELDS} == wire
    assert Detection.from_dict(det.as_dict()) == det == Detection.from_wire(det.as_dict())

    sent = []

    class FakeClient:  # what the trainer posts, and the service's answer: the same form
        def create_session(self, **_):
            return {"id": "s"}

        def stream_frames(self, sid, frames, batch_size):
            for frame in frames:
                sent.append(frame.detections)
                wire = [DetectionWire.model_validate(d).model_dump() for d in frame.detections]
                yield {"index": frame.index, "detections": wire}

        def close_session(self, sid):
            pass

    (tmp_path / "0.png").write_bytes(image_bytes(np.random.default_rng(0)))
    seq = selftrain.PosedSequence("s", [tmp_path / "0.png"], np.eye(4)[None], camera, np.zeros(1))
    _, recorded = selftrain.stream_sequence(FakeClient(), seq, "n", {}, {0: [det]})
    assert sent == [[wire]] and recorded[0] == [_finite(det)]


def test_a_frame_is_answered_as_its_models_would_dump_it():
    """The frame routes answer plain JSON data (no model per detection); it is what
    FrameOut, with DetectionWire.of and LabelOut.of, dumps: the same fields, in order, the
    same values (non-finite ones null, a NumPy track id a number)."""
    from service.api.routes.frames import _frame_answer
    from service.schemas import FrameOut
    from service.session_frames import FrameResult

    labels = [
        EDGE_CASES[0].with_(track_id=np.int64(4), extra={"origin": "human", "corrections": ["c1"],
                                                         "n_obs": 3, "r": math.nan}),
        EDGE_CASES[2].with_(track_id=9, extra={"revision": 5, "nested": {"x": [math.inf, 1.0]}}),
    ]  # fmt: skip
    result = FrameResult("s1", 3, 7, list(EDGE_CASES), labels, "precomputed", None, False)
    plain = ("session_id", "index", "revision", "source", "model_version", "replayed")
    model = FrameOut.model_construct(
        **{name: getattr(result, name) for name in plain},
        detections=[DetectionWire.of(d) for d in result.detections],
        labels=[LabelOut.of(d) for d in result.labels],
        labels_deferred=result.labels_deferred,
    )
    answer = _frame_answer(result)
    assert list(answer) == list(FrameOut.model_fields)
    assert json.dumps(answer) == json.dumps(json.loads(model.model_dump_json()))
    assert json.loads(json.dumps(answer))["labels"][0]["extra"]["r"] is None
    assert FrameOut.model_validate(answer).labels[0].track_id == 4
