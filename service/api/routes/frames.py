"""Frame routes: add a frame (multipart or raw image body) or a batch of frames (multipart),
read a frame, its labels, a preview."""

from __future__ import annotations

from collections.abc import Callable
from typing import IO, Annotated, Any, Literal, TypeVar, cast

import pydantic_core
from fastapi import APIRouter, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import PlainTextResponse
from pydantic import BaseModel, ValidationError

from mapping.contracts.detections import Detection
from mapping.geometry.camera import Camera
from mapping.labels.difficulty import select
from service.api.deps import ERRORS, DifficultyQuery, Svc, Tenant, detections_out
from service.errors import InvalidInput
from service.exports import labels_text, preview_reduction, render_preview
from service.images import decode_image
from service.schemas import (
    MAX_BATCH_FRAMES,
    FrameBatchMeta,
    FrameBatchOut,
    FrameInfo,
    FrameList,
    FrameMeta,
    FrameOut,
    FrameSource,
    LabelOut,
    LabelsOut,
    label_wire,
)
from service.sessions import FrameInput, FrameResult
from service.uploads import BodyReader, form_parts

router = APIRouter(prefix="/v1/sessions/{session_id}/frames", tags=["frames"], responses=ERRORS)

Index = Annotated[int, Path(ge=0, le=10**9, description="Frame index.")]
M = TypeVar("M", bound=BaseModel)
_FORM_PART_BYTES = 1 << 20  # a single frame's meta: 256 detections are ≈ 90 KB


def _frame_answer(result: FrameResult) -> dict[str, Any]:
    """``result`` as :class:`FrameOut`'s JSON data, field by field: what ``FrameOut`` with
    :meth:`DetectionWire.of` and :meth:`LabelOut.of` would dump (a test holds the two
    equal), without a model per detection: a batch of 32 answers ≈ 700 detections and
    labels, and a model each cost more than the JSON of it."""
    return {
        "session_id": result.session_id,
        "index": result.index,
        "revision": result.revision,
        "source": result.source,
        "model_version": result.model_version,
        "replayed": result.replayed,
        "detections": [d.as_wire() for d in result.detections],
        "labels": [label_wire(d) for d in result.labels],
        "labels_deferred": result.labels_deferred,
    }


def _json(data: dict[str, Any]) -> Response:
    """The answer, serialised here (in the worker thread), not validated again."""
    return Response(pydantic_core.to_json(data), media_type="application/json")


def _validated(model: type[M], text: bytes | str, where: str) -> M:
    """``text`` as JSON of ``model``; a 422 naming the first error's field under ``where``
    (``meta.T_world_cam.0``; a batch's frames as ``frames[3].T_world_cam.0``)."""
    try:
        return model.model_validate_json(text)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = [str(p) for p in first["loc"]]
        if where == "batch" and len(loc) >= 2 and loc[0] == "frames":
            field = ".".join([f"frames[{loc[1]}]", *loc[2:]])
        else:
            field = ".".join(["meta", *loc])
        raise InvalidInput(first["msg"], field) from None


def _frame_input(meta: FrameMeta, image: bytes | None) -> FrameInput:
    detections = None
    if meta.detections is not None:
        detections = [d.to_detection() for d in meta.detections]
    return FrameInput(meta.index, meta.timestamp, meta.T_world_cam, image, detections)


def _one_each(parts: list[tuple[str, bytes]]) -> dict[str, bytes]:
    """The parts by name; a name given twice is a 422 naming it."""
    named: dict[str, bytes] = {}
    for name, data in parts:
        if name in named:
            count = sum(n == name for n, _ in parts)
            raise InvalidInput(f"one {name} part per frame, got {count}", name)
        named[name] = data
    return named


async def _admitted(
    request: Request, weight: int, work: Callable[[IO[bytes]], Response]
) -> Response:
    """Runs ``work`` on the request's spooled body in the thread pool, once the request has
    an admission slot (503 when the service is overloaded; nothing runs when the client
    left while it waited). The body is read only then, within ``body_timeout_s`` (408)."""
    settings = request.app.state.services.settings
    body = BodyReader(request.receive)
    async with request.app.state.admission.slot(gone=body.gone, weight=weight):
        spool = await body.spool(settings.body_timeout_s)
        try:
            return await run_in_threadpool(work, spool)
        finally:
            spool.close()


def _upload(name: str) -> dict:
    ref = {"$ref": f"#/components/schemas/{name}"}
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": ref}}}}


@router.post("", response_model=FrameOut, openapi_extra=_upload("FrameUpload"))
async def add_frame(session_id: str, request: Request, tenant: Tenant, svc: Svc) -> Response:
    """Adds a frame (multipart: ``meta``, JSON FrameMeta, and ``image``). Acknowledged =
    durable: frame, detections and map update.

    With ``detections`` in ``meta`` the model is not run and the image is optional. Retrying
    the same request is idempotent; frames may arrive in any order. Under overload it is
    refused at once (503 + Retry-After); it is dropped, uncommitted, when its client leaves
    before an admission slot frees up.
    """
    content_type = request.headers.get("content-type", "")
    limit = {"meta": _FORM_PART_BYTES, "*": svc.settings.max_body_bytes}

    def work(spool: IO[bytes]) -> Response:
        parts = _one_each(form_parts(spool, content_type, 8, limit))
        if set(parts) - {"meta", "image"}:
            unknown = sorted(set(parts) - {"meta", "image"})[0]
            raise InvalidInput("unknown part (expected meta and image)", unknown)
        if "meta" not in parts:
            raise InvalidInput("Field required", "meta")
        meta = _validated(FrameMeta, parts["meta"], "meta")
        result = svc.sessions.add_frame(tenant, session_id, _frame_input(meta, parts.get("image")))
        return _json(_frame_answer(result))

    return await _admitted(request, 1, work)


@router.post("/batch", response_model=FrameBatchOut, openapi_extra=_upload("FrameBatchUpload"))
async def add_frames(
    session_id: str,
    request: Request,
    tenant: Tenant,
    svc: Svc,
    count: Annotated[
        int,
        Query(
            ge=1,
            le=MAX_BATCH_FRAMES,
            description="The frames in the batch (as many as meta lists; at most "
            "MAX_BATCH_FRAMES): admission control weighs the request by them before its "
            "body is read.",
        ),
    ],
) -> Response:
    """Adds up to MAX_BATCH_FRAMES frames of one session in ONE commit (multipart: ``meta``,
    JSON FrameBatchMeta, and ``frames[i].image`` for each frame with an image).

    A 2xx means every frame of it is durable; a bad frame is a 422 naming it
    (``frames[3].T_world_cam``) and nothing of the batch is committed. Frames stored already
    (a re-sent batch) are answered ``replayed``. Each frame is answered as POST …/frames
    answers it, in order.
    """
    content_type = request.headers.get("content-type", "")
    limit = {"meta": svc.settings.max_batch_bytes, "*": svc.settings.max_batch_bytes}

    def work(spool: IO[bytes]) -> Response:
        parts = _one_each(form_parts(spool, content_type, 1 + count, limit))
        if "meta" not in parts:
            raise InvalidInput("Field required", "meta")
        meta = _validated(FrameBatchMeta, parts.pop("meta"), "batch")
        if len(meta.frames) != count:
            raise InvalidInput(
                f"lists {len(meta.frames)} frames; count says {count}", "meta.frames"
            )
        images = {f"frames[{i}].image" for i in range(count)}
        if set(parts) - images:
            raise InvalidInput("no such frame in meta (expected frames[i].image)",
                               sorted(set(parts) - images)[0])  # fmt: skip
        frames = [
            _frame_input(f, parts.get(f"frames[{i}].image")) for i, f in enumerate(meta.frames)
        ]
        results = svc.sessions.add_frames(tenant, session_id, frames)
        return _json({"session_id": session_id, "frames": [_frame_answer(r) for r in results]})

    return await _admitted(request, count, work)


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
) -> Response:
    """Adds a frame whose body is the raw image (JPEG or PNG)."""

    def work(spool: IO[bytes]) -> Response:
        frame = FrameInput(index, timestamp, _pose_query(T_world_cam), image=spool.read())
        return _json(_frame_answer(svc.sessions.add_frame(tenant, session_id, frame)))

    return await _admitted(request, 1, work)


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
        source=cast(FrameSource, frame.source),  # checked by FrameInfo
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
    difficulty: DifficultyQuery = "all",
) -> Response:
    """The frame's labels at the current map revision (header X-Map-Revision), with the
    session's corrections applied (its revision in X-Session-Version; each label's ``origin``
    says where it came from). ``kitti`` gives a KITTI label file (16 fields, the last the
    label confidence). ``difficulty`` keeps
    the labels of that KITTI level (each label carries its ``truncated`` and ``occluded``)."""
    version, revision, labels = svc.sessions.labels(tenant, session_id, index)
    labels = select(labels, difficulty)
    headers = {"X-Map-Revision": str(revision), "X-Session-Version": str(version)}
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
    _, revision, labels = svc.sessions.labels(tenant, session_id, index)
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
