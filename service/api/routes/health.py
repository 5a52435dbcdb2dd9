"""Health (no key), readiness (no key) and Prometheus metrics (any valid key).

``/healthz`` and ``/readyz`` are ``async``, take no dependency and touch neither the thread
pool nor a lock that other requests hold, so they answer under any load: readiness is the
state cached by :class:`service.readiness.ReadinessWatch` (refreshed in its own thread).
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from service.api.deps import ERRORS, Svc, Tenant
from service.schemas import Health, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    """The process is up (answered on the event loop, whatever the load)."""
    return Health(status="ok")


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}})
async def readyz(request: Request, response: Response) -> Readiness:
    """Ready when the store answers and the default model is loaded (503 otherwise); the
    state of the last check, at most about a second old."""
    state = request.app.state.readiness.state()
    if not state.ready:
        response.status_code = 503
    return Readiness(ready=state.ready, model_version=state.model_version, reason=state.reason)


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}, 401: ERRORS[401]},
)
def metrics(svc: Svc, _tenant: Tenant) -> Response:
    """Prometheus metrics: frames, stage/HTTP latency histograms, queue depth, errors."""
    return Response(svc.metrics.render(), media_type="text/plain; version=0.0.4")
