"""Framework errors in the documented shape ``{"error": {"type", "field", "message"}}`` (unknown
routes, wrong methods, unparseable bodies), ``Allow`` listing every method, and a 500 that
keeps the keep-alive connection."""

from __future__ import annotations

import http.client
import json

import httpx
import pytest

from service.config import Settings
from service.main import create_app
from tests.service.conftest import AUTH_A, CAMERA_JSON
from tests.service.inprocess import make_app, serving


def error_of(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"error"}, body
    assert set(body["error"]) == {"type", "field", "message"}, body
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    return body["error"]


@pytest.fixture(scope="module")
def sid(server) -> str:
    r = httpx.post(server.url + "/v1/sessions", json={"camera": CAMERA_JSON}, headers=AUTH_A)
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.mark.parametrize("path", ["/nope", "/v1/nope", "/v1/sessions/x/y/z"])
def test_unknown_route_is_404_in_the_error_shape(client_a, path):
    assert error_of(client_a.get(path), 404)["type"] == "not_found"


def test_wrong_method_is_405_and_allow_lists_every_method(client_a, sid):
    err = client_a.delete("/v1/sessions")
    assert error_of(err, 405)["type"] == "method_not_allowed"
    assert {"GET", "POST"} <= {m.strip() for m in err.headers["Allow"].split(",")}
    r = client_a.patch(f"/v1/sessions/{sid}/frames/0")
    error_of(r, 405)
    assert {"GET", "PUT"} <= {m.strip() for m in r.headers["Allow"].split(",")}


@pytest.mark.parametrize(
    ("path", "methods"),
    [
        ("/v1/sessions", {"GET", "POST"}),
        ("/v1/sessions/{sid}", {"GET", "DELETE"}),
        ("/v1/sessions/{sid}/frames", {"GET", "POST"}),
        ("/v1/sessions/{sid}/frames/0", {"GET", "PUT"}),
        ("/v1/models", {"GET", "POST"}),
    ],
)
def test_options_lists_every_method_of_the_path(client_a, sid, path, methods):
    r = client_a.options(path.format(sid=sid))
    error_of(r, 405)
    assert methods <= {m.strip() for m in r.headers["Allow"].split(",")}, r.headers["Allow"]


@pytest.mark.parametrize(
    "path",
    [
        "/healthz",
        "/readyz",
        "/metrics",
        "/openapi.json",
        "/v1/sessions",
        "/v1/sessions/{sid}",
        "/v1/sessions/{sid}/frames",
        "/v1/sessions/{sid}/map",
        "/v1/models",
    ],
)
def test_head_answers_wherever_get_does(client_a, sid, path):
    # A load balancer's HEAD health check saw 405 (the service down) though Allow listed HEAD.
    url = path.format(sid=sid)
    get, head = client_a.get(url), client_a.head(url)
    assert get.status_code == 200, get.text
    assert head.status_code == 200, (head.status_code, head.text)
    assert head.content == b""
    assert head.headers["content-type"] == get.headers["content-type"]
    if path != "/metrics":  # its counters move between the two requests
        assert int(head.headers["content-length"]) == len(get.content)


def test_head_is_refused_as_get_is(server, client_a, sid):
    assert httpx.head(server.url + "/v1/sessions").status_code == 401  # no key, as GET
    assert client_a.head(f"/v1/sessions/{sid}/frames/7").status_code == 404
    r = client_a.head("/v1/logs")  # POST only: HEAD is not allowed where GET is not
    assert r.status_code == 405 and r.content == b""
    assert "HEAD" not in r.headers["Allow"] and "POST" in r.headers["Allow"]
    with httpx.stream("HEAD", f"{server.url}/healthz") as r:  # and keeps the connection
        assert r.status_code == 200 and r.read() == b""
    metrics = client_a.get("/metrics").text  # counted as HEAD, under its route
    assert 'selfsup3d_http_requests_total{method="HEAD",route="/healthz",status="200"}' in metrics


def test_bad_multipart_is_400(client_a, sid):
    url = f"/v1/sessions/{sid}/frames"
    r = client_a.post(url, content=b"abc", headers={"Content-Type": "multipart/form-data"})
    err = error_of(r, 400)
    assert err["type"] == "bad_request" and err["field"] == "body"
    nameless = b"--xx\r\nContent-Type: text/plain\r\n\r\nabc\r\n--xx--\r\n"
    r = client_a.post(
        url, content=nameless, headers={"Content-Type": "multipart/form-data; boundary=xx"}
    )
    assert error_of(r, 400)["field"] == "body"


def test_multipart_part_over_1_mib_is_400(client_a, sid):
    meta = json.dumps({"index": 0, "T_world_cam": [0.0] * 12, "pad": "x" * 2**20})
    r = client_a.post(f"/v1/sessions/{sid}/frames", data={"meta": meta})
    err = error_of(r, 400)
    assert err["type"] == "bad_request" and err["field"] == "body"
    assert client_a.get(f"/v1/sessions/{sid}/frames").json()["indices"] == []


def test_json_nested_too_deep_is_400(client_a):
    deep = "[" * 100_000 + "]" * 100_000
    r = client_a.post("/v1/sessions", content=deep, headers={"Content-Type": "application/json"})
    err = error_of(r, 400)
    assert err["type"] == "bad_request" and err["field"] == "body"


@pytest.mark.parametrize("body", [b"hello", b'{"camera": ', b"\xff\xfe"])
def test_non_json_body_names_the_body(client_a, body):
    r = client_a.post("/v1/sessions", content=body, headers={"Content-Type": "application/json"})
    err = error_of(r, 422)
    assert err["type"] == "invalid_input" and err["field"] == "body", err


def test_400_and_retry_after_are_documented():
    schema = create_app(Settings(api_keys="")).openapi()
    for path, method in [
        ("/v1/sessions", "post"),
        ("/v1/sessions/{session_id}/frames", "post"),
        ("/v1/sessions/{session_id}/frames/{index}", "put"),
    ]:
        responses = schema["paths"][path][method]["responses"]
        assert {"400", "503"} <= set(responses), (path, sorted(responses))
        assert "Retry-After" in responses["503"]["headers"]


def test_a_500_keeps_the_keep_alive_connection(tmp_path, model_path):
    """An unexpected exception is a JSON 500, and the next request on the same connection is
    answered (before: Starlette re-raised, uvicorn closed the connection → ReadError)."""
    app = make_app(tmp_path, model_path)

    @app.get("/test/boom")
    async def boom() -> dict:
        raise RuntimeError("boom")

    with serving(app) as url:
        host, port = url.removeprefix("http://").split(":")
        conn = http.client.HTTPConnection(host, int(port), timeout=10)
        try:
            conn.request("GET", "/test/boom")
            first = conn.getresponse()
            body = json.loads(first.read())
            assert first.status == 500
            assert body["error"]["type"] == "internal" and "boom" not in body["error"]["message"]
            sock = conn.sock
            assert sock is not None and not first.will_close
            conn.request("GET", "/healthz")  # same socket: http.client reconnects only if closed
            second = conn.getresponse()
            assert second.status == 200 and json.loads(second.read()) == {"status": "ok"}
            assert conn.sock is sock
        finally:
            conn.close()
        with httpx.Client(base_url=url) as c:  # and as a pooled client sees it
            for _ in range(3):
                assert c.get("/test/boom").status_code == 500
                assert c.get("/healthz").status_code == 200
