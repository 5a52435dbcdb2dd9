"""Review routes: a person's corrections (make, list, undo), the corrected labels of many
frames at once, the review page's bundle, and a frame's stored image."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Path, Query, Response

from mapping.review.review import UNATTACHED, Review
from service.api.deps import ERRORS, Svc, Tenant
from service.errors import InvalidInput, ResourceNotFound
from service.review_schemas import (
    AllLabelsOut,
    CorrectionIn,
    CorrectionList,
    CorrectionOut,
    FrameLabels,
    FramePose,
    ReviewOut,
    UndoOut,
)
from service.schemas import CameraOut, LabelOut
from service.session_reviews import with_attachment

router = APIRouter(prefix="/v1/sessions/{session_id}", tags=["review"], responses=ERRORS)

Index = Annotated[int, Path(ge=0, le=10**9, description="Frame index.")]
_MEDIA = {"png": "image/png", "jpg": "image/jpeg"}


@router.post("/corrections", status_code=201, response_model=CorrectionOut)
def add_correction(
    session_id: str, tenant: Tenant, svc: Svc, body: Annotated[CorrectionIn, Body()]
) -> CorrectionOut:
    """Makes one correction (committed, like a frame, before the answer). A correction of a
    car that another correction changed after ``revision`` is a 409 naming that one."""
    svc.sessions.get(tenant, session_id)
    stored = svc.sessions.reviews.create(session_id, body.model_dump())
    return CorrectionOut.of(stored)


@router.get("/corrections", response_model=CorrectionList)
def list_corrections(session_id: str, tenant: Tenant, svc: Svc) -> CorrectionList:
    """The live corrections in the order they were made, each with where it attaches now."""
    svc.sessions.get(tenant, session_id)
    version, review = svc.sessions.reviews.review(session_id)
    out = [CorrectionOut.of(with_attachment(c.as_dict(), review)) for c in review.corrections]
    return CorrectionList(
        session_id=session_id,
        revision=version,
        corrections=out,
        unattached=[c.id for c in out if c.attached.status == UNATTACHED],
    )


@router.delete("/corrections/{correction_id}", response_model=UndoOut)
def undo_correction(session_id: str, correction_id: str, tenant: Tenant, svc: Svc) -> UndoOut:
    """Undoes a correction: the labels are those of the map without it."""
    svc.sessions.get(tenant, session_id)
    revision = svc.sessions.reviews.undo(session_id, correction_id)
    return UndoOut(id=correction_id, revision=revision, undone=True)


@router.get("/labels", response_model=AllLabelsOut)
def get_all_labels(
    session_id: str,
    tenant: Tenant,
    svc: Svc,
    first: Annotated[int, Query(ge=0, le=10**9, description="First frame.")] = 0,
    last: Annotated[int | None, Query(ge=0, le=10**9, description="Last frame.")] = None,
) -> Response:
    """The corrected labels of every frame in ``first..last`` (all by default), one snapshot."""
    svc.sessions.get(tenant, session_id)
    if last is not None and last < first:
        raise InvalidInput("last must be ≥ first", "last")
    indices = [
        i
        for i in svc.sessions.frame_indices(tenant, session_id)
        if first <= i and (last is None or i <= last)
    ]

    def read(version: int, review: Review) -> AllLabelsOut:
        return AllLabelsOut.model_construct(
            session_id=session_id,
            version=version,
            revision=review.map.revision,
            frames=[
                FrameLabels.model_construct(
                    index=i, labels=[LabelOut.of(d) for d in review.labels(i)]
                )
                for i in indices
                if i in review.map.state.frames
            ],
        )

    body = svc.sessions.reviews.read(session_id, read)
    return Response(
        body.model_dump_json(),
        media_type="application/json",
        headers={"X-Session-Version": str(body.version)},
    )


@router.get("/review", response_model=ReviewOut)
def get_review(session_id: str, tenant: Tenant, svc: Svc) -> ReviewOut:
    """What the review page draws besides labels and images: the camera, every frame's pose,
    the cars in the world, the reviewed frames and the corrections."""
    record = svc.sessions.get(tenant, session_id)
    frames = {f.index: f for f in svc.sessions.store.iter_frames(session_id)}
    version, review = svc.sessions.reviews.review(session_id)
    return ReviewOut(
        session_id=session_id,
        version=version,
        revision=review.map.revision,
        camera=CameraOut(**record.camera),
        frames=[
            FramePose(index=i, T_world_cam=f.T_world_cam, has_image=f.image_sha is not None)
            for i, f in sorted(frames.items())
        ],
        cars=ReviewOut.safe_cars(review.cars_json()),
        reviewed=[[a, b] for a, b in review.reviewed],
        corrections=[
            CorrectionOut.of(with_attachment(c.as_dict(), review)) for c in review.corrections
        ],
    )


@router.get(
    "/frames/{index}/image",
    response_class=Response,
    responses={200: {"content": {"image/png": {}, "image/jpeg": {}}, "description": "Image."}},
)
def get_image(session_id: str, index: Index, tenant: Tenant, svc: Svc) -> Response:
    """The frame's image as it was stored (404 when the frame came without one)."""
    frame = svc.sessions.frame(tenant, session_id, index)
    if frame.image_sha is None:
        raise ResourceNotFound(f"frame {index} has no image", "index")
    data = svc.sessions.store.get_blob(frame.image_sha)
    media = _MEDIA.get(frame.image_ext or "", "application/octet-stream")
    return Response(data, media_type=media, headers={"Cache-Control": "private, max-age=3600"})
