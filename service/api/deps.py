"""FastAPI dependencies (services, settings, the caller's tenant) and record → schema helpers."""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from fastapi import Depends, HTTPException, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from mapping.contracts.detections import Detection
from service.config import Settings
from service.jobs import JobRunner
from service.metrics import Metrics
from service.models import ModelRegistry
from service.schemas import DetectionWire, ErrorOut, ModelOut
from service.sessions import SessionService
from service.store import Store

__all__ = [
    "ERRORS",
    "DifficultyQuery",
    "Services",
    "Svc",
    "Tenant",
    "detections_out",
    "model_out",
]


# Which labels a consumer takes (mapping.labels.difficulty): KITTI's levels on each label's
# own truncated / occluded / box height; "all" (the default) takes every car the map labels.
DifficultyQuery = Annotated[
    Literal["easy", "moderate", "hard", "all"],
    Query(description="KITTI difficulty of the labels to return (easy, moderate, hard, all)"),
]


@dataclass
class Services:
    """Everything the routes use; built once by the lifespan, kept on ``app.state``."""

    settings: Settings
    store: Store
    metrics: Metrics
    registry: ModelRegistry
    sessions: SessionService
    jobs: JobRunner


def get_services(request: Request) -> Services:
    services: Services = request.app.state.services  # set by the lifespan
    return services


_bearer = HTTPBearer(auto_error=False, description="API key: 'Authorization: Bearer KEY'.")


def get_tenant(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> str:
    """The tenant of the request's API key; 401 without a valid one (the key is never logged)."""
    if credentials is None or not credentials.credentials:
        raise HTTPException(
            401, "missing API key (Authorization: Bearer KEY)", {"WWW-Authenticate": "Bearer"}
        )
    given = credentials.credentials.encode()
    tenant = None
    for key, owner in get_services(request).settings.tenants_by_key.items():
        if hmac.compare_digest(key.encode(), given):  # compare all: constant time per key
            tenant = owner
    if tenant is None:
        raise HTTPException(401, "invalid API key", {"WWW-Authenticate": "Bearer"})
    return tenant


Svc = Annotated[Services, Depends(get_services)]
Tenant = Annotated[str, Depends(get_tenant)]

ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorOut, "description": why}
    for code, why in {
        400: "Malformed request: the body cannot be parsed (JSON, multipart, a part over "
        "1 MiB, JSON nested too deeply).",
        401: "Missing or invalid API key.",
        404: "Unknown (or another tenant's) session, frame or model.",
        408: "A frame upload's body did not arrive within SELFSUP3D_BODY_TIMEOUT_S once the "
        "request was admitted.",
        409: "Conflicts with the current state.",
        413: "Body larger than the configured limit (the message names it).",
        422: "Invalid input; the error names the field.",
        503: "Not ready (e.g. no model), or overloaded: too many requests running and "
        "waiting (header Retry-After: seconds to wait before retrying).",
    }.items()
}
ERRORS[503]["headers"] = {
    "Retry-After": {
        "description": "When overloaded: seconds to wait before retrying.",
        "schema": {"type": "integer"},
    }
}


def model_out(row: dict[str, Any]) -> ModelOut:
    return ModelOut(**{k: row[k] for k in ModelOut.model_fields})


def detections_out(detections: list[Detection]) -> list[DetectionWire]:
    return [DetectionWire.of(d) for d in detections]
