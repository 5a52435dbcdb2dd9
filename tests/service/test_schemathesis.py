"""Property-based API testing against the live server's OpenAPI schema (schemathesis):
no 5xx for any generated request, and every response matches the schema."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.service.conftest import AUTH_A, CAMERA_JSON, image_bytes, pose_forward

pytestmark = pytest.mark.slow


def test_api_conforms(server):
    """Every operation, a few generated cases each (schemathesis' pytest plugin does not
    support this pytest version, so the operations are driven with hypothesis directly)."""
    schema = schemathesis.openapi.from_url(server.url + "/openapi.json")
    checks = (status_code_conformance, content_type_conformance, response_schema_conformance)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 18

    def known_session() -> str:
        """A real session with three frames, so generated cases also reach deeper code."""
        with httpx.Client(base_url=server.url, headers=AUTH_A) as c:
            sid = c.post("/v1/sessions", json={"camera": CAMERA_JSON}).json()["id"]
            for k in range(3):
                meta = {"index": k, "T_world_cam": pose_forward(k).ravel().tolist()}
                image = image_bytes(np.random.default_rng(k))
                c.post(f"/v1/sessions/{sid}/frames", data={"meta": json.dumps(meta)},
                       files={"image": ("i.png", image)})  # fmt: skip
        return sid

    active = httpx.get(server.url + "/v1/models", headers=AUTH_A).json()["active"]
    for operation in operations:
        _check_operation(operation, known_session(), active, checks)


def _check_operation(operation, sid: str, active: str, checks) -> None:
    @given(case=operation.as_strategy(), real=st.booleans(), index=st.integers(0, 3))
    @settings(
        max_examples=6,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
    )
    def check(case, real, index):
        params = case.path_parameters or {}
        if real:  # half the cases address real resources
            known = {"session_id": sid, "index": index, "version": active}
            params.update({k: v for k, v in known.items() if k in params})
        response = case.call(headers=AUTH_A, timeout=30)
        assert response.status_code < 500, (case.method, case.path, response.text[:300])
        case.validate_response(response, checks=checks)

    check()
