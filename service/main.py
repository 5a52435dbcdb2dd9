"""The FastAPI application: ``create_app()`` with a lifespan that opens the store, loads the
default model once and resumes background jobs; error mapping; body limits; metrics.

Regenerate the committed contract after an intended API change with::

    .venv/bin/python -m service.main --openapi > service/openapi.json
"""

from __future__ import annotations

import json
import logging
import sys
import time
from contextlib import asynccontextmanager

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import __version__
from service.api.deps import Services
from service.api.routes import frames, health, logs, models, sessions
from service.config import Settings
from service.errors import (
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
from service.sessions import SessionService
from service.store import Store

__all__ = ["build_services", "create_app"]

log = logging.getLogger("selfsup3d.service")

_STATUS = {
    InvalidInput: (422, "invalid_input"),
    ResourceNotFound: (404, "not_found"),
    Conflict: (409, "conflict"),
    TooLarge: (413, "too_large"),
    NotReady: (503, "not_ready"),
}


def build_services(settings: Settings) -> Services:
    """Opens the store, registers the default model (fail fast if it is broken)."""
    store = Store(settings.data_dir, settings.db_timeout_s, settings.fsync)
    metrics = Metrics()
    registry = ModelRegistry(
        store, settings.intra_op_threads, settings.inference_slots, metrics.queue_wait
    )
    model_path = settings.resolved_model_path()
    if model_path is not None:
        row = registry.register_builtin(model_path)
        log.info("default model %s (%s)", row["version"], model_path)
    sessions_ = SessionService(store, registry, metrics)
    return Services(
        settings, store, metrics, registry, sessions_, JobRunner(sessions_, settings.job_workers)
    )


def _error(status: int, kind: str, message: str, field: str | None, headers=None) -> JSONResponse:
    body = {"error": {"type": kind, "field": field, "message": message}}
    return JSONResponse(body, status_code=status, headers=headers)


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
        metrics_holder["m"] = built.metrics
        resumed = built.jobs.resume_pending()
        if resumed:
            log.info("resumed %d background job(s)", resumed)
        try:
            yield
        finally:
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
        return _error(status, kind, exc.message, exc.field)

    @app.exception_handler(ModelInvalid)
    async def _model_invalid(_: Request, exc: ModelInvalid) -> JSONResponse:
        return _error(422, "invalid_input", str(exc), "model")

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
        loc = [str(p) for p in first.get("loc", ())]
        field = ".".join(loc[1:] if loc and loc[0] in {"body", "query", "path"} else loc)
        return _error(422, "invalid_input", str(first.get("msg")), field or None)

    @app.exception_handler(HTTPException)
    async def _http(_: Request, exc: HTTPException) -> JSONResponse:
        kinds = {401: "unauthorized", 404: "not_found", 405: "method_not_allowed", 413: "too_large"}
        field = "body" if exc.status_code == 413 else None
        return _error(
            exc.status_code,
            kinds.get(exc.status_code, "http"),
            str(exc.detail),
            field,
            getattr(exc, "headers", None),
        )

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error")
        return _error(500, "internal", f"internal error ({type(exc).__name__})", None)

    app.add_middleware(_BodyLimit, settings=settings)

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
