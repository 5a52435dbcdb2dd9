"""Frame routes: add a frame (multipart or raw image body), read it, its labels, a preview."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Literal

from fastapi import APIRouter, File, Form, Path, Query, Request, Response, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import PlainTextResponse
from pydantic import ValidationError

from mapping.contracts.detections import Detection
from mapping.geometry.camera import Camera
from service.api.deps import ERRORS, Svc, Tenant, detections_out
from service.errors import InvalidInput
from service.exports import labels_text, preview_reduction, render_preview
from service.images import decode_image
from service.schemas import FrameInfo, FrameList, FrameMeta, FrameOut, LabelOut, LabelsOut
from service.sessions import FrameInput, FrameResult

router = APIRouter(prefix="/v1/sessions/{session_id}/frames", tags=["frames"], responses=ERRORS)

Index = Annotated[int, Path(ge=0, le=10**9, description="Frame index.")]


def _frame_out(result: FrameResult) -> FrameOut:
    return FrameOut(
        session_id=result.session_id,
        index=result.index,
        revision=result.revision,
        source=result.source,
        model_version=result.model_version,
        replayed=result.replayed,
        detections=detections_out(result.detections),
        labels=[LabelOut.of(d) for d in result.labels],
        labels_deferred=result.labels_deferred,
    )


def _parse_meta(meta: str) -> FrameMeta:
    try:
        return FrameMeta.model_validate_json(meta)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in ("meta", *first["loc"]))
        raise InvalidInput(first["msg"], where) from None


async def _admitted(request: Request, work: Callable[[], FrameResult]) -> FrameOut:
    """Runs ``work`` in the thread pool once the request has an admission slot (503 when the
    service is overloaded; nothing runs when the client left while it waited)."""
    async with request.app.state.admission.slot(gone=request.is_disconnected):
        result = await run_in_threadpool(work)
    return _frame_out(result)


@router.post("", response_model=FrameOut)
async def add_frame(
    session_id: str,
    request: Request,
    tenant: Tenant,
    svc: Svc,
    meta: Annotated[
        str,
        Form(
            description="JSON: {index, timestamp, T_world_cam (12 or 16 numbers), "
            "detections (optional, precomputed)} — see FrameMeta.",
            min_length=2,
            json_schema_extra={
                "contentMediaType": "application/json",
                "contentSchema": {"$ref": "#/components/schemas/FrameMeta"},
            },
        ),
    ],
    image: Annotated[UploadFile | None, File(description="JPEG or PNG.")] = None,
) -> FrameOut:
    """Adds a frame (multipart). Acknowledged = durable: frame, detections and map update.

    With ``detections`` in ``meta`` the model is not run and the image is optional. Retrying
    the same request is idempotent; frames may arrive in any order. Under overload it is
    refused at once (503 + Retry-After); it is dropped, uncommitted, when its client leaves
    before an admission slot frees up.
    """

    form = await request.form()  # already parsed for the parameters above: no second read
    for name in ("meta", "image"):
        if len(parts := form.getlist(name)) > 1:
            raise InvalidInput(f"one {name} part per frame, got {len(parts)}", name)

    def work() -> FrameResult:
        parsed = _parse_meta(meta)
        data = image.file.read() if image is not None else None
        frame = FrameInput(
            index=parsed.index,
            timestamp=parsed.timestamp,
            T_world_cam=parsed.T_world_cam,
            image=data,
            detections=None
            if parsed.detections is None
            else [d.to_detection() for d in parsed.detections],
        )
        return svc.sessions.add_frame(tenant, session_id, frame)

    return await _admitted(request, work)


_IMAGE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
            "image/png": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


# 12 or 16 decimal numbers separated by commas or spaces (what _pose_query parses), so that the
# schema promises no more than the route accepts.
_NUMBER = r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?"
_POSE_PATTERN = rf"^[ ,]*{_NUMBER}([ ,]+{_NUMBER}){{11}}(([ ,]+{_NUMBER}){{4}})?[ ,]*$"


def _pose_query(text: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(" ", ",").split(",") if v]
    except ValueError:
        raise InvalidInput("expected comma-separated numbers", "T_world_cam") from None


@router.put("/{index}", response_model=FrameOut, openapi_extra=_IMAGE_BODY)
async def put_frame(
    session_id: str,
    index: Index,
    request: Request,
    tenant: Tenant,
    svc: Svc,
    T_world_cam: Annotated[
        str,
        Query(
            description="12 or 16 comma-separated numbers, row-major.",
            max_length=2000,
            pattern=_POSE_PATTERN,
        ),
    ],
    timestamp: Annotated[float, Query(allow_inf_nan=False)] = 0.0,
) -> FrameOut:
    """Adds a frame whose body is the raw image (JPEG or PNG)."""
    data = await request.body()

    def work() -> FrameResult:
        frame = FrameInput(index, timestamp, _pose_query(T_world_cam), image=data)
        return svc.sessions.add_frame(tenant, session_id, frame)

    return await _admitted(request, work)


@router.get("", response_model=FrameList)
def list_frames(session_id: str, tenant: Tenant, svc: Svc) -> FrameList:
    return FrameList(session_id=session_id, indices=svc.sessions.frame_indices(tenant, session_id))


@router.get("/{index}", response_model=FrameInfo)
def get_frame(session_id: str, index: Index, tenant: Tenant, svc: Svc) -> FrameInfo:
    """A committed frame: pose, its raw detections and the model version that made them."""
    frame = svc.sessions.frame(tenant, session_id, index)
    return FrameInfo(
        session_id=session_id,
        index=index,
        timestamp=frame.timestamp,
        T_world_cam=frame.T_world_cam,
        has_image=frame.image_sha is not None,
        source=frame.source,
        model_version=frame.model_version,
        detections=detections_out([Detection.from_dict(d) for d in frame.detections]),
    )


@router.get(
    "/{index}/labels",
    response_model=LabelsOut,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
)
def get_labels(
    session_id: str,
    index: Index,
    tenant: Tenant,
    svc: Svc,
    format: Annotated[Literal["json", "kitti"], Query(description="json or kitti")] = "json",
):
    """The frame's labels at the current map revision (header X-Map-Revision). ``kitti``
    gives a KITTI label file (16 fields, the last the label confidence)."""
    revision, labels = svc.sessions.labels(tenant, session_id, index)
    headers = {"X-Map-Revision": str(revision)}
    if format == "kitti":
        return PlainTextResponse(labels_text(labels), headers=headers)
    body = LabelsOut(
        session_id=session_id,
        index=index,
        revision=revision,
        labels=[LabelOut.of(d) for d in labels],
    )
    return Response(body.model_dump_json(), media_type="application/json", headers=headers)


@router.get(
    "/{index}/preview",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}, "description": "PNG preview."}},
)
def get_preview(session_id: str, index: Index, tenant: Tenant, svc: Svc) -> Response:
    """The frame with its map labels (3D boxes, green) and raw detections (orange).

    Cameras larger than 2048 px on a side (``PREVIEW_MAX_SIDE``) render scaled down to it."""
    record = svc.sessions.get(tenant, session_id)
    frame = svc.sessions.frame(tenant, session_id, index)
    revision, labels = svc.sessions.labels(tenant, session_id, index)
    camera = Camera.from_dict(record.camera)
    image = None
    if frame.image_sha is not None:
        image, _ = decode_image(
            svc.store.get_blob(frame.image_sha),
            (camera.width, camera.height),
            reduce=preview_reduction(camera),
        )
    detections = [Detection.from_dict(d) for d in frame.detections]
    png = render_preview(image, camera, detections, labels)
    return Response(png, media_type="image/png", headers={"X-Map-Revision": str(revision)})
