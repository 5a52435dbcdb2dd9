"""The FastAPI application: ``create_app()`` with a lifespan that opens the store, loads the
default model once and resumes background jobs; error mapping; body limits; admission control;
metrics.

Every error, the framework's included (unknown route, 405, unparseable body), answers
``{"error": {"type", "field", "message"}}``, and an unexpected exception becomes a JSON 500
inside the app (``_InternalErrors``), so the keep-alive connection survives it.

Regenerate the committed contract after an intended API change with::

    .venv/bin/python -m service.main --openapi > service/openapi.json
"""

from __future__ import annotations

import json
import logging
import re
import sys
import time
from contextlib import AsyncExitStack, asynccontextmanager

import anyio
from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import __version__
from service.admission import Admission, ClientGone, Shed
from service.api.deps import Services
from service.api.routes import frames, health, logs, models, sessions
from service.config import Settings
from service.errors import (
    Busy,
    Conflict,
    InvalidInput,
    NotReady,
    ResourceNotFound,
    ServiceError,
    TooLarge,
)
from service.inference import ModelInvalid
from service.jobs import JobRunner
from service.metrics import Metrics
from service.models import ModelRegistry
from service.readiness import ReadinessWatch, check_ready
from service.sessions import SessionService
from service.store import Store

__all__ = ["build_services", "create_app"]

log = logging.getLogger("selfsup3d.service")

_STATUS = {
    Busy: (503, "busy"),
    InvalidInput: (422, "invalid_input"),
    ResourceNotFound: (404, "not_found"),
    Conflict: (409, "conflict"),
    TooLarge: (413, "too_large"),
    NotReady: (503, "not_ready"),
}


def build_services(settings: Settings) -> Services:
    """Opens the store, registers the default model (fail fast if it is broken)."""
    store = Store(
        settings.data_dir,
        settings.db_timeout_s,
        settings.fsync,
        settings.database_url,
        settings.blob_store,
    )
    metrics = Metrics()
    registry = ModelRegistry(
        store, settings.intra_op_threads, settings.inference_slots, metrics.queue_wait
    )
    model_path = settings.resolved_model_path()
    if model_path is not None:
        row = registry.register_builtin(model_path)
        log.info("default model %s (%s)", row["version"], model_path)
    sessions_ = SessionService(store, registry, metrics, lock_timeout_s=settings.lock_timeout_s)
    return Services(
        settings, store, metrics, registry, sessions_, JobRunner(sessions_, settings.job_workers)
    )


def _error(status: int, kind: str, message: str, field: str | None, headers=None) -> JSONResponse:
    body = {"error": {"type": kind, "field": field, "message": message}}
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
                methods.add("HEAD")  # Starlette answers HEAD wherever GET is served
            table.append((re.compile(f"^{regex}/?$"), methods))
        app.state.allowed_methods = table
    return sorted({m for regex, methods in table if regex.match(path) for m in methods})


_METHODS = {"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"}


def _http_error(scope: Scope, exc: StarletteHTTPException) -> JSONResponse:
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
    return _error(status, _HTTP_KINDS.get(status, "http"), message, field, headers or None)


def _shed_response(exc: Shed) -> JSONResponse:
    return _error(503, "overloaded", exc.message, None, {"Retry-After": str(exc.retry_after_s)})


def _gone_response() -> JSONResponse:
    return _error(_CLIENT_GONE, "client_gone", "the client left before the work started", None)


class _InternalErrors:
    """Pure ASGI middleware: an unexpected exception becomes the JSON 500 here.

    Starlette's outermost ``ServerErrorMiddleware`` re-raises after its handler, and uvicorn
    then closes the keep-alive connection, so the client's next request on it fails. Nothing
    re-raises from here; a response that had already started is cut short (uvicorn closes
    that connection, as it must).
    """

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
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
                response = _http_error(scope, exc)
            else:
                log.exception("unhandled error")
                response = _error(500, "internal", f"internal error ({type(exc).__name__})", None)
            if not started:
                await response(scope, receive, send)


# Heavy reads that take an admission slot until their response starts; frame uploads, which
# take theirs in the route once the body is in (service.api.routes.frames).
_HEAVY_READS = re.compile(r"^/v1/sessions/[^/]+/(map|dataset|frames/[^/]+/preview)/?$")
_FRAME_WRITES = re.compile(r"^/v1/sessions/[^/]+/frames(/[^/]+)?/?$")


class _Admit:
    """Pure ASGI middleware of admission control.

    Previews, maps and datasets wait for an admission slot (503 + ``Retry-After`` when
    overloaded) and hold it until their response starts (a dataset's tar streams after the
    label snapshot, without a slot). A frame upload that arrives while the service is
    saturated is refused before its body is read or parsed (the route takes its slot later).
    """

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        method, path = scope["method"], scope["path"]
        if method in ("POST", "PUT") and _FRAME_WRITES.match(path):
            admission: Admission = scope["app"].state.admission
            if admission.saturated():
                await _shed_response(admission.shed_now())(scope, receive, send)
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
                await _shed_response(exc)(scope, replayed, send)
                return
            except ClientGone:
                await _gone_response()(scope, replayed, send)
                return

            async def sending(message: Message) -> None:
                if message["type"] == "http.response.start":
                    await held.aclose()  # the heavy part is done: free the slot
                await send(message)

            await self.app(scope, replayed, sending)


class _BodyLimit:
    """Pure ASGI middleware: 413 for bodies over the limit of their route, while streaming.

    A declared ``Content-Length`` over the limit is refused before anything is read; otherwise
    the bytes are counted as they arrive and reading stops at the limit.
    """

    def __init__(self, app: ASGIApp, settings: Settings):
        self.app = app
        self.settings = settings

    def _limit(self, path: str) -> int:
        if path.startswith("/v1/logs"):
            return self.settings.max_archive_bytes
        if path.rstrip("/") == "/v1/models":
            return self.settings.max_model_bytes
        return self.settings.max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self._limit(scope["path"])
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            response = _error(413, "too_large", f"body exceeds {limit} bytes", "body")
            await response(scope, receive, send)
            return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise HTTPException(413, f"body exceeds {limit} bytes")
            return message

        await self.app(scope, limited, send)


class _RequestMetrics:
    """Pure ASGI middleware: per-route request counts and latency histograms."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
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


def create_app(settings: Settings | None = None, services: Services | None = None) -> FastAPI:
    """The service application.

    Args:
        settings: defaults to ``Settings()`` (environment variables).
        services: prebuilt services (tests); by default the lifespan builds them from settings.
    """
    settings = settings or (services.settings if services else Settings())
    metrics_holder: dict[str, Metrics] = {}

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        built = services or build_services(settings)
        app.state.services = built
        app.state.admission = Admission(
            built.settings.max_inflight,
            built.settings.max_queue,
            built.settings.queue_timeout_s,
            built.metrics,
        )
        # Admitted work runs in anyio's thread pool: never let its limit queue it again.
        limiter = anyio.to_thread.current_default_thread_limiter()
        limiter.total_tokens = max(limiter.total_tokens, built.settings.max_inflight + 16)
        app.state.readiness = ReadinessWatch(lambda: check_ready(built.registry)).start()
        metrics_holder["m"] = built.metrics
        resumed = built.jobs.resume_pending()
        if resumed:
            log.info("resumed %d background job(s)", resumed)
        try:
            yield
        finally:
            app.state.readiness.stop()
            built.jobs.shutdown()

    app = FastAPI(
        title="selfsup3d labeling service",
        version=__version__,
        summary="Streams of images + poses in; detections, landmark maps and 3D labels out.",
        lifespan=lifespan,
    )
    for router in (health.router, sessions.router, frames.router, logs.router, models.router):
        app.include_router(router)

    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        status, kind = next(
            (v for cls, v in _STATUS.items() if isinstance(exc, cls)), (500, "internal")
        )
        headers = {"Retry-After": str(exc.retry_after_s)} if isinstance(exc, Busy) else None
        return _error(status, kind, exc.message, exc.field, headers)

    @app.exception_handler(ModelInvalid)
    async def _model_invalid(_: Request, exc: ModelInvalid) -> JSONResponse:
        return _error(422, "invalid_input", str(exc), "model")

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
        loc = [str(p) for p in first.get("loc", ())]
        message = str(first.get("msg"))
        if first.get("type") == "json_invalid":  # loc is ("body", byte position)
            position = loc[1] if len(loc) > 1 else "?"
            reason = (first.get("ctx") or {}).get("error", "")
            return _error(422, "invalid_input", f"{message} at byte {position}: {reason}", "body")
        field = ".".join(loc[1:] if loc and loc[0] in {"body", "query", "path"} else loc)
        return _error(422, "invalid_input", message, field or None)

    @app.exception_handler(StarletteHTTPException)  # fastapi's HTTPException is a subclass
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return _http_error(request.scope, exc)

    @app.exception_handler(Shed)
    async def _shed(_: Request, exc: Shed) -> JSONResponse:
        return _shed_response(exc)

    @app.exception_handler(ClientGone)
    async def _gone(_: Request, exc: ClientGone) -> JSONResponse:
        return _gone_response()

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        # Only reached if an exception escapes _InternalErrors (it catches them first).
        log.exception("unhandled error")
        return _error(500, "internal", f"internal error ({type(exc).__name__})", None)

    # Outermost last: metrics → JSON 500s → body limits → admission control → routes.
    app.add_middleware(_Admit)
    app.add_middleware(_BodyLimit, settings=settings)
    app.add_middleware(_InternalErrors)

    class _LazyMetrics:
        def __init__(self, inner: ASGIApp):
            self.inner = inner

        async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
            m = metrics_holder.get("m")
            if m is None or scope["type"] != "http":
                await self.inner(scope, receive, send)
                return
            await _RequestMetrics(self.inner, m)(scope, receive, send)

    app.add_middleware(_LazyMetrics)
    return app


def openapi_json() -> str:
    """The app's OpenAPI schema as stable, committed JSON text."""
    app = create_app(Settings(api_keys=""))
    return json.dumps(app.openapi(), indent=2, sort_keys=True) + "\n"


def _main(argv: list[str]) -> int:
    if argv == ["--openapi"]:
        sys.stdout.write(openapi_json())
        return 0
    print("usage: python -m service.main --openapi > service/openapi.json", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
