"""Model routes: list, upload (validated, not activated), activate (hot swap)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool

from service.api.deps import ERRORS, Svc, Tenant, model_out
from service.errors import InvalidInput
from service.schemas import ModelList, ModelOut

router = APIRouter(prefix="/v1/models", tags=["models"], responses=ERRORS)

_ONNX_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
    }
}


@router.get("", response_model=ModelList)
def list_models(tenant: Tenant, svc: Svc) -> ModelList:
    """The tenant's models and the shared builtin one, with the active version."""
    rows = svc.registry.list(tenant)
    return ModelList(
        active=svc.registry.active_version(tenant), models=[model_out(r) for r in rows]
    )


@router.post("", status_code=201, response_model=ModelOut, openapi_extra=_ONNX_BODY)
async def upload_model(
    request: Request,
    tenant: Tenant,
    svc: Svc,
    name: Annotated[str, Query(max_length=200)] = "",
) -> ModelOut:
    """Uploads an ONNX model (raw body). It is loaded and self-tested first: a corrupt model
    is rejected (422) and nothing changes. Upload does not activate it."""
    data = await request.body()
    if not data:
        raise InvalidInput("empty body", "model")
    row = await run_in_threadpool(svc.registry.upload, tenant, data, name)
    return model_out(row)


@router.post("/{version}/activate", response_model=ModelOut)
def activate_model(version: str, tenant: Tenant, svc: Svc) -> ModelOut:
    """Makes the model the tenant's active one. In-flight frames finish on the old model."""
    return model_out(svc.registry.activate(tenant, version))
