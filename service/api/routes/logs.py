"""Drive-log route: upload a KITTI odometry-layout archive; it becomes a background session."""

from __future__ import annotations

import uuid
from typing import Annotated

import anyio
from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool

from service.api.deps import ERRORS, Svc, Tenant
from service.jobs import ingest_drive_log
from service.schemas import SessionOptions, SessionOut

router = APIRouter(prefix="/v1/logs", tags=["drive logs"], responses=ERRORS)

_ARCHIVE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/x-tar": {"schema": {"type": "string", "format": "binary"}},
            "application/zip": {"schema": {"type": "string", "format": "binary"}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


@router.post("", status_code=202, response_model=SessionOut, openapi_extra=_ARCHIVE_BODY)
async def upload_drive_log(
    request: Request,
    tenant: Tenant,
    svc: Svc,
    name: Annotated[str, Query(max_length=200)] = "",
    score_threshold: Annotated[
        float | None,
        Query(
            ge=0.0,
            le=1.0,
            description="Detector threshold (default: the "
            "session default, SessionOptions.score_threshold).",
        ),
    ] = None,
    frame_window: Annotated[int | None, Query(ge=1, le=100000)] = None,
) -> SessionOut:
    """Uploads a drive log (tar or zip: image_2/, calib.txt, poses.txt, times.txt).

    The body is streamed to disk (never held in memory), checked (safe paths, every file
    present and well-formed) and then processed in the background; poll the session for
    progress.
    """
    uploads = svc.store.data_dir / "uploads"
    await anyio.to_thread.run_sync(lambda: uploads.mkdir(parents=True, exist_ok=True))
    token = uuid.uuid4().hex
    archive = uploads / f"{token}.archive"
    try:
        async with await anyio.open_file(archive, "wb") as f:
            async for chunk in request.stream():
                await f.write(chunk)
    except BaseException:
        archive.unlink(missing_ok=True)
        raise
    given = {"score_threshold": score_threshold, "frame_window": frame_window}
    options = SessionOptions.model_validate({k: v for k, v in given.items() if v is not None})
    record = await run_in_threadpool(
        ingest_drive_log,
        svc.jobs,
        tenant,
        archive,
        svc.store.data_dir / "logs" / token,
        name,
        options,
        svc.settings.max_extracted_bytes,
        svc.settings.max_image_pixels,
    )
    return SessionOut.of(record)
