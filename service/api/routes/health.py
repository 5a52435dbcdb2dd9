"""Health (no key), readiness (no key) and Prometheus metrics (any valid key)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.api.deps import ERRORS, Svc, Tenant
from service.errors import ServiceError
from service.models import SHARED_TENANT
from service.schemas import Health, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
def healthz() -> Health:
    """The process is up."""
    return Health(status="ok")


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}})
def readyz(svc: Svc, response: Response) -> Readiness:
    """Ready when the store answers and the default model is loaded (503 otherwise)."""
    try:
        version = svc.registry.active_version(SHARED_TENANT)
        if version is None:
            raise ServiceError("no model registered")
        svc.registry.get(SHARED_TENANT, version)
    except ServiceError as exc:
        response.status_code = 503
        return Readiness(ready=False, model_version=None, reason=exc.message)
    return Readiness(ready=True, model_version=version, reason=None)


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}, 401: ERRORS[401]},
)
def metrics(svc: Svc, _tenant: Tenant) -> Response:
    """Prometheus metrics: frames, stage/HTTP latency histograms, queue depth, errors."""
    return Response(svc.metrics.render(), media_type="text/plain; version=0.0.4")
