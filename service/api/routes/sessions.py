"""Session routes: create, list, get, close, delete, landmark map, dataset archive, re-run."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import StreamingResponse

from mapping.geometry.camera import Camera
from mapping.labels.difficulty import select
from service.api.deps import ERRORS, DifficultyQuery, Svc, Tenant
from service.cameras import check_pixels
from service.exports import dataset_tar
from service.schemas import MapOut, RerunRequest, SessionCreate, SessionList, SessionOut

router = APIRouter(prefix="/v1/sessions", tags=["sessions"], responses=ERRORS)


@router.post("", status_code=201, response_model=SessionOut)
def create_session(body: SessionCreate, tenant: Tenant, svc: Svc) -> SessionOut:
    """Creates a streaming session for one camera."""
    check_pixels(body.camera.width, body.camera.height, svc.settings.max_image_pixels)
    record = svc.sessions.create(tenant, body.name, body.camera.to_camera(), body.options)
    return SessionOut.of(record)


@router.get("", response_model=SessionList)
def list_sessions(tenant: Tenant, svc: Svc) -> SessionList:
    return SessionList(sessions=[SessionOut.of(r) for r in svc.sessions.list(tenant)])


@router.get("/{session_id}", response_model=SessionOut)
def get_session(session_id: str, tenant: Tenant, svc: Svc) -> SessionOut:
    """The session, with the progress of its background job (drive logs, re-runs)."""
    return SessionOut.of(svc.sessions.get(tenant, session_id))


@router.post("/{session_id}/close", response_model=SessionOut)
def close_session(session_id: str, tenant: Tenant, svc: Svc) -> SessionOut:
    """No more frames; labels, map and dataset stay available."""
    return SessionOut.of(svc.sessions.close(tenant, session_id))


@router.delete("/{session_id}", status_code=204, response_class=Response)
def delete_session(session_id: str, tenant: Tenant, svc: Svc) -> Response:
    svc.sessions.delete(tenant, session_id)
    return Response(status_code=204)


@router.get("/{session_id}/map", response_model=MapOut)
def get_map(session_id: str, tenant: Tenant, svc: Svc, response: Response) -> MapOut:
    """The landmark map (JSON) at the current revision (also in the X-Map-Revision header)."""
    revision, landmarks = svc.sessions.landmarks(tenant, session_id)
    response.headers["X-Map-Revision"] = str(revision)
    return MapOut.of(session_id, revision, landmarks)


@router.get(
    "/{session_id}/dataset",
    response_class=StreamingResponse,
    responses={200: {"content": {"application/x-tar": {}}, "description": "KITTI object tar."}},
)
def get_dataset(
    session_id: str, tenant: Tenant, svc: Svc, difficulty: DifficultyQuery = "all"
) -> StreamingResponse:
    """The labeled dataset in KITTI object layout (image_2/, label_2/, calib/), a streamed tar.

    The labels are one snapshot of the map (revision in X-Map-Revision and manifest.json)
    with the session's corrections applied, those of KITTI level ``difficulty`` (the manifest
    says which); the manifest lists the frames a person reviewed (``reviewed_frames``).
    """
    record = svc.sessions.get(tenant, session_id)
    version, revision, frames, labels, review = svc.sessions.all_labels(tenant, session_id)
    labels = {k: select(v, difficulty) for k, v in labels.items()}
    exported = {f.index for f in frames if f.image_sha is not None}
    reviewed = sorted({k for a, b in review.reviewed for k in range(a, b + 1)} & exported)
    stream = dataset_tar(
        session_id,
        revision,
        Camera.from_dict(record.camera),
        frames,
        labels,
        svc.sessions.iter_frame_images(frames),
        difficulty,
        reviewed=reviewed,
    )
    return StreamingResponse(
        stream,
        media_type="application/x-tar",
        headers={
            "Content-Disposition": f'attachment; filename="{session_id}.tar"',
            "X-Map-Revision": str(revision),
            "X-Session-Version": str(version),
        },
    )


@router.post("/{session_id}/rerun", status_code=202, response_model=SessionOut)
def rerun_session(session_id: str, body: RerunRequest, tenant: Tenant, svc: Svc) -> SessionOut:
    """Re-runs every image of the session with a model (default: the active one) in the
    background and rebuilds the map; precomputed detections are kept."""
    return SessionOut.of(svc.jobs.rerun(tenant, session_id, body.model_version))
