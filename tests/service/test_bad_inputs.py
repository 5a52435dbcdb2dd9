"""The bad-input corpus of the hardening issue: each request that once hung the service, cost a
frame seconds, or was accepted and then made every frame a 500, against a live server.

Every case is a 4xx naming the field at creation time; none leaves the service unable to
serve the next request.
"""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import onnx
import pytest

from mapping.contracts.detections import Detection
from service.errors import Busy
from service.schemas import MAX_DETECTIONS
from service.sessions import SessionService
from service.store import Store
from tests.service.conftest import CAMERA_JSON, det_json, pose_forward


def error_of_response(r: httpx.Response) -> dict:
    body = r.json()
    assert set(body) == {"error"}, body
    return body["error"]


# (map options, the field the 422 names). Each was a 201 and then a 500 on every frame (or a
# frame that never returned: hash_cell), or a session that silently labelled nothing.
BAD_MAP_OPTIONS = [
    ({"association": {"hash_cell": 0.0001}}, "options.map.association.hash_cell"),
    ({"association": {"iou_min": "x"}}, "options.map.association.iou_min"),
    ({"labels": {"min_depth": "1"}}, "options.map.labels.min_depth"),
    ({"association": {"max_cost": "inf"}}, "options.map.association.max_cost"),
    ({"association": {"score_threshold": None}}, "options.map.association.score_threshold"),
    ({"association": {"orb_features": -5}}, "options.map.association.orb_features"),
    ({"association": {"classes": "Car"}}, "options.map.association.classes"),
    ({"association": {"classes": []}}, "options.map.association.classes"),
    ({"fusion": {"weighting": "mean"}}, "options.map.fusion.weighting"),
    ({"association": {"max_range": 1e12}}, "options.map.association.max_range"),
    ({"labels": {"frame_window": 0}}, "options.map.labels.frame_window"),
    ({"labels": {"min_observations": True}}, "options.map.labels.min_observations"),
    ({"motion": {"heading": "yes"}}, "options.map.motion.heading"),
    ({"motion": {"nope": 1}}, "options.map.motion.nope"),
    ({"motion": 3}, "options.map.motion"),
    # The flat names of earlier versions are read into their groups, and named there.
    ({"motion_heading": "yes"}, "options.map.motion.heading"),
    ({"hash_cell": 0.0001}, "options.map.association.hash_cell"),
    ({"motion_z": 2.0, "motion": {"z": 2.5}}, "options.map"),  # the same field twice
    ({"motion_z": 2.0, "motion": 3}, "options.map"),
]


@pytest.mark.parametrize(("options", "field"), BAD_MAP_OPTIONS)
def test_a_bad_map_option_is_a_422_naming_it(client_a, options, field):
    r = client_a.post("/v1/sessions", json={"camera": CAMERA_JSON, "options": {"map": options}})
    assert r.status_code == 422, r.text
    assert error_of_response(r)["field"] == field


def test_map_options_are_typed_in_the_contract(client_a):
    schemas = client_a.get("/openapi.json").json()["components"]["schemas"]
    groups = schemas["MapOptions"]["properties"]
    assert list(groups) == ["association", "fusion", "motion", "existence", "labels",
                            "calibration"]  # fmt: skip
    assert schemas["MapOptions"]["additionalProperties"] is False
    association = schemas["MapAssociationOptions"]
    hash_cell = association["properties"]["hash_cell"]
    assert hash_cell["type"] == "number" and hash_cell["minimum"] >= 1.0
    assert hash_cell["default"] == 25.0 and hash_cell["description"]
    assert association["properties"]["classes"]["type"] == "array"
    assert association["additionalProperties"] is False
    assert schemas["MapMotionOptions"]["properties"]["z"]["exclusiveMinimum"] == 0.0


def test_good_map_options_are_stored_with_their_defaults(client_a):
    body = {"camera": CAMERA_JSON,
            "options": {"map": {"association": {"hash_cell": 10, "classes": ["Car", "Van"]},
                                "motion_z": 2.5}}}  # fmt: skip
    r = client_a.post("/v1/sessions", json=body)
    assert r.status_code == 201, r.text
    stored = r.json()["options"]["map"]
    assert stored["association"]["hash_cell"] == 10.0
    assert stored["association"]["classes"] == ["Car", "Van"]
    assert stored["motion"]["z"] == 2.5  # given by its old flat name
    assert stored["labels"]["min_observations"] == 5  # the default, stored explicitly


def _same_car(n: int) -> list[dict]:
    det = Detection(alpha=0.0, bbox=(120, 30, 200, 80), dims=(1.5, 1.6, 3.9),
                    location=(0.0, 1.6, 10.0), rotation_y=0.0, score=0.9)  # fmt: skip
    return [det_json(det)] * n


def test_too_many_fleet_detections_are_a_422(client_a):
    sid = client_a.post("/v1/sessions", json={"camera": CAMERA_JSON}).json()["id"]
    meta = {"index": 0, "T_world_cam": pose_forward(0).ravel().tolist()}
    meta["detections"] = _same_car(MAX_DETECTIONS + 1)
    r = client_a.post(f"/v1/sessions/{sid}/frames", data={"meta": json.dumps(meta)})
    assert r.status_code == 422 and error_of_response(r)["field"] == "meta.detections"
    meta["detections"] = _same_car(MAX_DETECTIONS)  # the cap itself is accepted
    r = client_a.post(f"/v1/sessions/{sid}/frames", data={"meta": json.dumps(meta)})
    assert r.status_code == 200, r.text


def _with_metadata(src, dst, **changes) -> None:
    model = onnx.load(str(src))
    for prop in model.metadata_props:
        if prop.key in changes:
            prop.value = changes[prop.key]
    onnx.save(model, str(dst))


def test_a_model_whose_output_contradicts_its_metadata_is_refused(client_a, model_path, tmp_path):
    # One anchor more in the metadata than the output has: uploaded (201) and activated
    # (200) before, and then every frame was a 500.
    meta = {p.key: p.value for p in onnx.load(str(model_path)).metadata_props}
    anchors = json.loads(meta["anchors"])
    bad = tmp_path / "nine_anchors.onnx"
    _with_metadata(model_path, bad, anchors=json.dumps([*anchors, anchors[-1] * 1.5]))
    r = client_a.post("/v1/models", params={"name": "bad"}, content=bad.read_bytes())
    assert r.status_code == 422, r.text
    error = error_of_response(r)
    assert error["field"] == "model" and "does not match its metadata" in error["message"]
    assert len(client_a.get("/v1/models").json()["models"]) >= 1  # nothing else changed


def test_another_tenants_model_cannot_rerun_my_session(client_a, client_b, model_dir):
    # Tenant B named tenant A's private version in a re-run: 202, and B's frames were
    # re-detected with A's model (the version lookup hit the model cache before the tenant).
    r = client_a.post(
        "/v1/models", params={"name": "a-only"}, content=(model_dir / "model_v2.onnx").read_bytes()
    )
    assert r.status_code == 201, r.text
    version = r.json()["version"]
    sid = client_b.post("/v1/sessions", json={"camera": CAMERA_JSON}).json()["id"]
    r = client_b.post(f"/v1/sessions/{sid}/rerun", json={"model_version": version})
    assert r.status_code == 404, r.text
    assert error_of_response(r)["field"] == "model_version"  # as the request names it
    assert client_b.get(f"/v1/sessions/{sid}").json()["status"] == "open"
    r = client_b.post(f"/v1/models/{version}/activate")
    assert r.status_code == 404


def test_the_service_still_answers_after_the_corpus(client_a):
    assert client_a.get("/healthz").status_code == 200
    assert client_a.get("/v1/sessions").status_code == 200
    assert np.isfinite(len(client_a.get("/v1/sessions").json()["sessions"]))


def test_no_request_waits_on_a_busy_session_without_limit(tmp_path, camera):
    # GET …/map and DELETE once waited for ever behind a frame that never ended.
    sessions = SessionService(Store(tmp_path, fsync=False), registry=None, lock_timeout_s=0.2)
    sid = sessions.create("t", "s", camera).id
    with sessions._maps.lock(sid):  # another request holds the session
        start = time.perf_counter()
        with pytest.raises(Busy) as info:
            sessions.landmarks("t", sid)
        assert time.perf_counter() - start < 2.0
    assert info.value.retry_after_s >= 1
    assert sessions.landmarks("t", sid)[0] == 0  # free again
