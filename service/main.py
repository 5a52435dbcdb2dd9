"""The FastAPI application: ``create_app()`` with a lifespan that opens the store, loads the
default model once and resumes background jobs; error mapping; body limits; admission control;
metrics.

Every error, the framework's included (unknown route, 405, unparseable body), answers
``{"error": {"type", "field", "message"}}``, and an unexpected exception becomes a JSON 500
inside the app (:class:`service.middleware.InternalErrors`), so the keep-alive connection
survives it.

Regenerate the committed contract after an intended API change with::

    .venv/bin/python -m service.main --openapi > service/openapi.json
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import AsyncIterator, Mapping
from contextlib import asynccontextmanager
from typing import Any

import anyio
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, SecretStr
from starlette.exceptions import HTTPException as StarletteHTTPException

from mapping.review.corrections import OPS as CORRECTION_OPS
from service import __version__
from service.admission import Admission, ClientGone, Shed
from service.api.deps import Services
from service.api.routes import frames, health, logs, models, reviews, sessions
from service.config import Settings
from service.errors import (
    BadRequest,
    Busy,
    Conflict,
    InvalidInput,
    NotReady,
    ResourceNotFound,
    ServiceError,
    TimedOut,
    TooLarge,
)
from service.inference import ModelInvalid
from service.jobs import JobRunner
from service.metrics import Metrics
from service.middleware import (
    Admit,
    BodyLimit,
    HeadAsGet,
    InternalErrors,
    RequestMetrics,
    error_response,
    gone_response,
    http_error,
    shed_response,
)
from service.models import ModelRegistry
from service.readiness import ReadinessWatch, check_ready
from service.review_page import mount_review_page
from service.schemas import UPLOAD_SCHEMAS, FrameBatchMeta, FrameMeta
from service.session_reviews import ConflictingCorrection
from service.sessions import SessionService
from service.store import Store

__all__ = ["build_services", "create_app"]

log = logging.getLogger("selfsup3d.service")

_STATUS = {
    BadRequest: (400, "bad_request"),
    TimedOut: (408, "timeout"),
    Busy: (503, "busy"),
    InvalidInput: (422, "invalid_input"),
    ResourceNotFound: (404, "not_found"),
    Conflict: (409, "conflict"),
    TooLarge: (413, "too_large"),
    NotReady: (503, "not_ready"),
}


def build_services(settings: Settings, metrics: Metrics | None = None) -> Services:
    """Opens the store, registers the default model (fail fast if it is broken).

    Args:
        settings: the service's settings.
        metrics: where the services count (default: a new :class:`Metrics`); the app passes
            the one its request metrics already use.
    """
    store = Store(
        settings.data_dir,
        settings.db_timeout_s,
        settings.fsync,
        settings.database_url,
        settings.blob_store,
    )
    metrics = metrics or Metrics()
    registry = ModelRegistry(
        store, settings.intra_op_threads, settings.inference_slots, metrics.queue_wait
    )
    model_path = settings.resolved_model_path()
    if model_path is not None:
        row = registry.register_builtin(model_path)
        log.info("default model %s (%s)", row["version"], model_path)
    sessions_ = SessionService(store, registry, metrics, lock_timeout_s=settings.lock_timeout_s)
    jobs = JobRunner(
        sessions_,
        settings.job_workers,
        settings.job_lease_s,
        settings.job_poll_s,
        settings.job_slice_frames,
        settings.job_budget_s,
    )
    return Services(settings, store, metrics, registry, sessions_, jobs)


def _add_error_handlers(app: FastAPI) -> None:
    """Domain, validation and framework errors → the documented JSON error shape."""

    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        status, kind = next(
            (v for cls, v in _STATUS.items() if isinstance(exc, cls)), (500, "internal")
        )
        headers = {"Retry-After": str(exc.retry_after_s)} if isinstance(exc, Busy) else None
        more = {"correction": exc.correction} if isinstance(exc, ConflictingCorrection) else {}
        return error_response(status, kind, exc.message, exc.field, headers, **more)

    @app.exception_handler(ModelInvalid)
    async def _model_invalid(_: Request, exc: ModelInvalid) -> JSONResponse:
        return error_response(422, "invalid_input", str(exc), "model")

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        first: Mapping[str, Any] = (
            exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
        )
        loc = [str(p) for p in first.get("loc", ())]
        message = str(first.get("msg"))
        if first.get("type") == "json_invalid":  # loc is ("body", byte position)
            position = loc[1] if len(loc) > 1 else "?"
            reason = (first.get("ctx") or {}).get("error", "")
            return error_response(
                422, "invalid_input", f"{message} at byte {position}: {reason}", "body"
            )
        if first.get("type") in ("union_tag_invalid", "union_tag_not_found"):
            tag = str((first.get("ctx") or {}).get("discriminator", "")).strip("'")
            loc = [*loc, tag]  # the tag names the field: a correction's "op"
        elif len(loc) > 2 and loc[0] == "body" and loc[1] in CORRECTION_OPS:
            loc = [loc[0], *loc[2:]]  # the tagged model's name is not a field
        field = ".".join(loc[1:] if loc and loc[0] in {"body", "query", "path"} else loc)
        return error_response(422, "invalid_input", message, field or None)

    @app.exception_handler(StarletteHTTPException)  # fastapi's HTTPException is a subclass
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return http_error(request.scope, exc)

    @app.exception_handler(Shed)
    async def _shed(_: Request, exc: Shed) -> JSONResponse:
        return shed_response(exc)

    @app.exception_handler(ClientGone)
    async def _gone(_: Request, exc: ClientGone) -> JSONResponse:
        return gone_response()

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        # Only reached if an exception escapes InternalErrors (it catches them first).
        log.exception("unhandled error")
        return error_response(500, "internal", f"internal error ({type(exc).__name__})", None)


def create_app(settings: Settings | None = None, services: Services | None = None) -> FastAPI:
    """The service application.

    Args:
        settings: defaults to ``Settings()`` (environment variables).
        services: prebuilt services (tests); by default the lifespan builds them from settings.
    """
    settings = settings or (services.settings if services else Settings())
    # Built before the app, so that the request metrics count from the first request on.
    metrics = services.metrics if services else Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        built = services or build_services(settings, metrics)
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
        built.jobs.gate = app.state.admission.thread_gate()  # a job's frames take slots too
        queued = built.jobs.resume_pending()  # claims its share of the shared queue
        if queued:
            log.info("%d background job(s) in the queue", queued)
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
    routers = (health.router, sessions.router, frames.router, reviews.router, logs.router,
               models.router)  # fmt: skip
    for router in routers:
        app.include_router(router)
    mount_review_page(app)

    _add_error_handlers(app)
    _document_form_json(app, FrameMeta, FrameBatchMeta)

    # Outermost last: metrics → HEAD as GET → JSON 500s → body limits → admission → routes.
    app.add_middleware(Admit)
    app.add_middleware(BodyLimit, settings=settings)
    app.add_middleware(InternalErrors)
    app.add_middleware(HeadAsGet)
    app.add_middleware(RequestMetrics, metrics=metrics)
    return app


def _without_nulls(value: Any) -> Any:
    """``value`` with its None-valued keys dropped, recursively (as FastAPI writes the schema)."""
    if isinstance(value, dict):
        return {k: _without_nulls(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_without_nulls(v) for v in value]
    return value


def _document_form_json(app: FastAPI, *models: type[BaseModel]) -> None:
    """Adds ``models`` (JSON carried in a form field, e.g. a frame's ``meta``) and the models
    they use to the OpenAPI components, so that the contract describes them, with the
    multipart bodies that carry them (:data:`~service.schemas.UPLOAD_SCHEMAS`). A model that
    they and a route both use must come out the same: one schema per model, in and out."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = generate()
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model in models:
                top = model.model_json_schema(ref_template="#/components/schemas/{model}")
                for name, sub in {**top.pop("$defs", {}), model.__name__: top}.items():
                    sub = _without_nulls(sub)
                    if components.setdefault(name, sub) != sub:
                        raise RuntimeError(f"OpenAPI: two different schemas named {name}")
            components.update(UPLOAD_SCHEMAS)
        assert app.openapi_schema is not None  # generate() keeps the schema there
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def openapi_json() -> str:
    """The app's OpenAPI schema as stable, committed JSON text."""
    app = create_app(Settings(api_keys=SecretStr("")))
    return json.dumps(app.openapi(), indent=2, sort_keys=True) + "\n"


def _main(argv: list[str]) -> int:
    if argv == ["--openapi"]:
        sys.stdout.write(openapi_json())
        return 0
    print("usage: python -m service.main --openapi > service/openapi.json", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
