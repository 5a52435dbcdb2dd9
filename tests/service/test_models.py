"""Models: upload (validated), corrupt models rejected, activation per tenant, re-run."""

from __future__ import annotations

import numpy as np

from service.client import Client, ServiceHTTPError
from tests.service.conftest import CAMERA_JSON, image_bytes, pose_forward


def test_upload_activate_and_rerun(server, model_dir):
    rng = np.random.default_rng(0)
    with Client(server.url, "key-a") as a, Client(server.url, "key-b") as b:
        builtin = a.models()["active"]
        assert [m["version"] for m in a.models()["models"]] == [builtin]

        corrupt = model_dir / "corrupt.onnx"
        corrupt.write_bytes((model_dir / "model_v2.onnx").read_bytes()[:5000])
        try:
            a.upload_model(corrupt)
            raise AssertionError("a corrupt model was accepted")
        except ServiceHTTPError as exc:
            assert exc.status == 422 and exc.field == "model"
        assert a.models()["active"] == builtin and len(a.models()["models"]) == 1

        session = a.create_session(CAMERA_JSON)
        for k in range(3):
            a.add_frame(session["id"], k, pose_forward(k), image=image_bytes(rng))

        v2 = a.upload_model(model_dir / "model_v2.onnx", name="v2")
        assert not v2["active"] and not v2["shared"] and v2["version"] != builtin
        assert a.upload_model(model_dir / "model_v2.onnx")["version"] == v2["version"]  # idempotent
        assert a.models()["active"] == builtin  # upload does not activate
        try:
            b.activate_model(v2["version"])  # another tenant's model is invisible
            raise AssertionError("tenant b activated tenant a's model")
        except ServiceHTTPError as exc:
            assert exc.status == 404
        assert a.activate_model(v2["version"])["active"]
        assert b.models()["active"] == builtin  # tenants are independent

        r = a.add_frame(session["id"], 3, pose_forward(3), image=image_bytes(rng))
        assert r["model_version"] == v2["version"]
        assert a.labels(session["id"], 0)["revision"] >= 4

        rerun = a.rerun(session["id"])
        assert rerun["status"] == "processing"
        done = a.wait(session["id"], timeout=60, poll=0.05)
        assert done["status"] == "open" and done["frames"] == 4, done
        versions = {
            a._request("GET", f"/v1/sessions/{session['id']}/frames/{k}").json()["model_version"]
            for k in range(4)
        }
        assert versions == {v2["version"]}
        try:
            a.rerun(session["id"], model_version="0000000000000000")
            raise AssertionError("unknown model accepted")
        except ServiceHTTPError as exc:
            assert exc.status == 404 and exc.field == "model_version"  # the body names it so


def test_active_version_is_read_once_per_ttl_and_at_once_after_a_local_change(tmp_path, model_dir):
    """Two registries on one store stand for two replicas: a change made through one is
    what the other serves once its cached read is older than ``active_ttl_s``; the one
    that made it serves it at once. Within the TTL, frames read no model rows. The TTL runs
    on a clock the test moves, so a slow machine cannot expire it early."""
    from service.models import ModelRegistry
    from service.store import Store

    store = Store(tmp_path / "store", fsync=False)
    now = [0.0]
    here = ModelRegistry(store, slots=1, active_ttl_s=0.5, clock=lambda: now[0])
    there = ModelRegistry(store, slots=1, active_ttl_s=0.5, clock=lambda: now[0])
    builtin = here.register_builtin(model_dir / "model.onnx")["version"]
    assert there.get("t").version == builtin
    v2 = here.upload("t", (model_dir / "model_v2.onnx").read_bytes(), "v2")["version"]

    reads = []
    original = store.active_model
    store.active_model = lambda tenant: reads.append(tenant) or original(tenant)
    here.activate("t", v2)
    assert here.get("t").version == v2  # at once where it was changed
    assert there.get("t").version == builtin  # the other still serves its cached read
    reads.clear()
    for _ in range(20):
        there.get("t")
    assert reads == []
    now[0] += 0.4
    assert there.get("t").version == builtin  # still inside the TTL
    now[0] += 0.2
    assert there.get("t").version == v2  # ... until its TTL has passed
