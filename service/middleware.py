"""The service's pure ASGI middleware and its error answers, in the documented shape
``{"error": {"type", "field", "message"}}``.

* :class:`HeadAsGet`: HEAD answered wherever GET is (as GET, without the body);
* :class:`InternalErrors`: an unexpected exception becomes the JSON 500 here, so the
  keep-alive connection survives it;
* :class:`Admit`: admission control of heavy reads (previews, maps, datasets, a drive's labels
  and its review bundle) and the early refusal of frame uploads while saturated
  (:mod:`service.admission`);
* :class:`BodyLimit`: 413 for bodies over their route's limit, while streaming;
* :class:`RequestMetrics`: per-route request counts and latency histograms.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Mapping
from contextlib import AsyncExitStack

import anyio
from fastapi import FastAPI, HTTPException
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.admission import Admission, ClientGone, Shed
from service.config import Settings
from service.metrics import Metrics

__all__ = [
    "Admit",
    "BodyLimit",
    "HeadAsGet",
    "InternalErrors",
    "RequestMetrics",
    "error_response",
    "gone_response",
    "http_error",
    "shed_response",
]

log = logging.getLogger("selfsup3d.service")


def error_response(
    status: int,
    kind: str,
    message: str,
    field: str | None,
    headers: Mapping[str, str] | None = None,
    **more: str,
) -> JSONResponse:
    body = {"error": {"type": kind, "field": field, "message": message, **more}}
    return JSONResponse(body, status_code=status, headers=headers)


_HTTP_KINDS = {
    400: "bad_request",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    413: "too_large",
}
# Client closed the request (nginx's convention): answered to nobody, counted in the metrics.
_CLIENT_GONE = 499


def _allowed_methods(app: FastAPI, path: str) -> list[str]:
    """Every method that some operation of ``path`` accepts (the ``Allow`` of a 405), from the
    app's OpenAPI paths (the router's internals differ between FastAPI versions)."""
    table = getattr(app.state, "allowed_methods", None)
    if table is None:
        table = []
        for template, operations in app.openapi().get("paths", {}).items():
            regex = re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template))
            methods = {m.upper() for m in operations if m.upper() in _METHODS}
            if "GET" in methods:
                methods.add("HEAD")  # HeadAsGet answers HEAD wherever GET is served
            table.append((re.compile(f"^{regex}/?$"), methods))
        app.state.allowed_methods = table
    return sorted({m for regex, methods in table if regex.match(path) for m in methods})


_METHODS = {"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"}


def http_error(scope: Scope, exc: StarletteHTTPException) -> JSONResponse:
    """A framework (or route) HTTPException in the documented error shape."""
    status = exc.status_code
    headers = dict(getattr(exc, "headers", None) or {})
    if status == 405 and "app" in scope:
        allowed = _allowed_methods(scope["app"], scope["path"])
        if allowed:
            headers["Allow"] = ", ".join(allowed)
    field = "body" if status in (400, 413) else None
    message = str(exc.detail)
    if status == 400 and message == "There was an error parsing the body":
        message = "the body could not be parsed (malformed, or JSON nested too deeply)"
    return error_response(status, _HTTP_KINDS.get(status, "http"), message, field, headers or None)


def shed_response(exc: Shed) -> JSONResponse:
    return error_response(
        503, "overloaded", exc.message, None, {"Retry-After": str(exc.retry_after_s)}
    )


def gone_response() -> JSONResponse:
    return error_response(
        _CLIENT_GONE, "client_gone", "the client left before the work started", None
    )


class _HttpMiddleware:
    """A pure ASGI middleware of HTTP requests: :meth:`http` handles them; anything else
    (lifespan, websockets) passes straight through to ``app``."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        await self.http(scope, receive, send)

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        raise NotImplementedError


class HeadAsGet(_HttpMiddleware):
    """Pure ASGI middleware: HEAD is answered wherever GET is, as GET with the body left out
    (its headers, ``Content-Length`` included, are GET's).

    FastAPI's routes answer HEAD with a 405 (a load balancer's HEAD health check saw the
    service down). The request goes on as GET in a copy of the scope, so the server, which
    holds the original, still knows it answers a HEAD; where GET is not served either, the
    405's ``Allow`` has no HEAD.
    """

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return
        as_get = dict(scope, method="GET")

        async def headless(message: Message) -> None:
            if message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        try:
            await self.app(as_get, receive, headless)
        finally:
            if "route" in as_get:  # for the request metrics, outside
                scope["route"] = as_get["route"]


class InternalErrors(_HttpMiddleware):
    """Pure ASGI middleware: an unexpected exception becomes the JSON 500 here.

    Starlette's outermost ``ServerErrorMiddleware`` re-raises after its handler, and uvicorn
    then closes the keep-alive connection, so the client's next request on it fails. Nothing
    re-raises from here; a response that had already started is cut short (uvicorn closes
    that connection, as it must).
    """

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        started = False

        async def sending(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, sending)
        except Exception as exc:
            if isinstance(exc, StarletteHTTPException):
                response = http_error(scope, exc)
            else:
                log.exception("unhandled error")
                response = error_response(
                    500, "internal", f"internal error ({type(exc).__name__})", None
                )
            if not started:
                await response(scope, receive, send)


# Heavy reads that take an admission slot until their response starts (a drive's labels at
# once cost every frame's label policy on a map revision's first read); frame uploads, which
# take theirs in the route once the body is in (service.api.routes.frames).
_HEAVY_READS = re.compile(
    r"^/v1/sessions/[^/]+/(map|dataset|labels|review|frames/[^/]+/preview)/?$"
)
_FRAME_WRITES = re.compile(r"^/v1/sessions/[^/]+/frames(/[^/]+)?/?$")
_FRAME_BATCH = re.compile(r"^/v1/sessions/[^/]+/frames/batch/?$")


class Admit(_HttpMiddleware):
    """Pure ASGI middleware of admission control.

    Previews, maps and datasets wait for an admission slot (503 + ``Retry-After`` when
    overloaded) and hold it until their response starts (a dataset's tar streams after the
    label snapshot, without a slot). A frame upload that arrives while the service is
    saturated is refused before its body is read or parsed (the route takes its slot later).
    """

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        method, path = scope["method"], scope["path"]
        if method in ("POST", "PUT") and _FRAME_WRITES.match(path):
            admission: Admission = scope["app"].state.admission
            if admission.saturated():
                await shed_response(admission.shed_now())(scope, receive, send)
                return
        if method not in ("GET", "HEAD") or not _HEAVY_READS.match(path):
            await self.app(scope, receive, send)
            return
        admission = scope["app"].state.admission
        buffered: list[Message] = []  # read while polling for a disconnect; replayed

        async def gone() -> bool:
            if not buffered or buffered[-1]["type"] != "http.disconnect":
                with anyio.CancelScope() as scope_:
                    scope_.cancel()  # only a message that is there already
                    buffered.append(await receive())
            return bool(buffered) and buffered[-1]["type"] == "http.disconnect"

        async def replayed() -> Message:
            return buffered.pop(0) if buffered else await receive()

        async with AsyncExitStack() as held:
            try:
                await held.enter_async_context(admission.slot(gone=gone))
            except Shed as exc:
                await shed_response(exc)(scope, replayed, send)
                return
            except ClientGone:
                await gone_response()(scope, replayed, send)
                return

            async def sending(message: Message) -> None:
                if message["type"] == "http.response.start":
                    await held.aclose()  # the heavy part is done: free the slot
                await send(message)

            await self.app(scope, replayed, sending)


class BodyLimit(_HttpMiddleware):
    """Pure ASGI middleware: 413 for bodies over the limit of their route, while streaming.

    A declared ``Content-Length`` over the limit is refused before anything is read; otherwise
    the bytes are counted as they arrive and reading stops at the limit.
    """

    def __init__(self, app: ASGIApp, settings: Settings):
        super().__init__(app)
        self.settings = settings

    def _limit(self, path: str) -> tuple[int, str]:
        if path.startswith("/v1/logs"):
            return self.settings.max_archive_bytes, "SELFSUP3D_MAX_ARCHIVE_BYTES"
        if path.rstrip("/") == "/v1/models":
            return self.settings.max_model_bytes, "SELFSUP3D_MAX_MODEL_BYTES"
        if _FRAME_BATCH.match(path):
            return self.settings.max_batch_bytes, "SELFSUP3D_MAX_BATCH_BYTES"
        return self.settings.max_body_bytes, "SELFSUP3D_MAX_BODY_BYTES"

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        limit, setting = self._limit(scope["path"])
        message = f"body exceeds {limit} bytes ({setting})"
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            response = error_response(413, "too_large", message, "body")
            await response(scope, receive, send)
            return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            received = await receive()
            if received["type"] == "http.request":
                seen += len(received.get("body", b""))
                if seen > limit:
                    raise HTTPException(413, message)
            return received

        await self.app(scope, limited, send)


class RequestMetrics(_HttpMiddleware):
    """Pure ASGI middleware: per-route request counts and latency histograms."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        super().__init__(app)
        self.metrics = metrics

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        start = time.perf_counter()
        status = [500]

        async def sending(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, sending)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            method = scope["method"]
            self.metrics.http_requests.labels(method, route, str(status[0])).inc()
            self.metrics.http_seconds.labels(method, route).observe(time.perf_counter() - start)
            if status[0] >= 400:
                self.metrics.errors.labels(str(status[0])).inc()
