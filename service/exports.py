"""What leaves the service as files: the KITTI object-layout dataset archive and PNG previews."""

from __future__ import annotations

import io
import json
import tarfile
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from mapping.contracts.detections import Detection
from mapping.contracts.kitti import format_object_line, write_calib_file
from mapping.evaluation.drawing import draw_box_2d, draw_box_3d
from mapping.geometry.camera import Camera
from service.store import FrameRecord

__all__ = [
    "PREVIEW_MAX_SIDE",
    "calib_text",
    "dataset_tar",
    "labels_text",
    "preview_camera",
    "preview_reduction",
    "render_preview",
]


def labels_text(labels: Iterable[Detection]) -> str:
    """KITTI label file content (16 fields: the label confidence is the score)."""
    return "".join(format_object_line(d, with_score=True) + "\n" for d in labels)


def calib_text(camera: Camera) -> str:
    """KITTI object calib file content for a session camera (P0..P3 = P, identity extrinsics)."""
    P = camera.P.ravel()
    calib = {
        "P0": P,
        "P1": P,
        "P2": P,
        "P3": P,
        "R0_rect": np.eye(3).ravel(),
        "Tr_velo_to_cam": np.eye(3, 4).ravel(),
        "Tr_imu_to_velo": np.eye(3, 4).ravel(),
    }
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calib.txt"
        write_calib_file(path, calib)
        return path.read_text(encoding="utf-8")


class _Chunks(io.RawIOBase):
    """A write-only file that collects what tarfile writes, drained after every member."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []

    def writable(self) -> bool:
        return True

    # tarfile writes bytes; RawIOBase declares any buffer, which 3.11 cannot name outside
    # typeshed (_typeshed, which no image holds).
    def write(self, data: bytes) -> int:  # type: ignore[override]
        self._parts.append(bytes(data))
        return len(data)

    def drain(self) -> bytes:
        out, self._parts = b"".join(self._parts), []
        return out


def dataset_tar(
    session_id: str,
    revision: int,
    camera: Camera,
    frames: list[FrameRecord],
    labels: dict[int, list[Detection]],
    images: Iterator[tuple[FrameRecord, bytes]],
    difficulty: str = "all",
    *,
    reviewed: Sequence[int] = (),
) -> Iterator[bytes]:
    """Streams a session's labeled dataset as a tar in KITTI object layout.

    ``image_2/NNNNNN.{png,jpg}``, ``label_2/NNNNNN.txt``, ``calib/NNNNNN.txt`` for every frame
    that has an image, plus ``manifest.json`` (session, map revision, frames, reviewed frames,
    model versions). A frame's files are named by its index, zero-padded to six digits (frame 12:
    ``000012``); the manifest lists frames by index.
    One member at a time is produced, so memory does not grow with the dataset.

    Args:
        session_id: the session (written to the manifest).
        revision: the map revision of ``labels``.
        camera: the session camera.
        frames: the session's frames in index order.
        labels: frame index → labels at ``revision``.
        images: (frame, image bytes) for the frames with an image, lazily read.
        difficulty: the KITTI level ``labels`` were chosen at (written to the manifest).
        reviewed: indices of the frames a person reviewed (their labels are complete), written
            to the manifest sorted as ``reviewed_frames``.

    Yields:
        Chunks of the tar stream.
    """
    sink = _Chunks()
    tar = tarfile.open(fileobj=sink, mode="w|", format=tarfile.PAX_FORMAT)
    now = time.time()
    calib = calib_text(camera).encode()

    def add(name: str, data: bytes) -> bytes:
        info = tarfile.TarInfo(name)
        info.size, info.mtime, info.mode = len(data), now, 0o644
        tar.addfile(info, io.BytesIO(data))
        return sink.drain()

    written = []
    for frame, data in images:
        stem = f"{frame.index:06d}"
        yield add(f"image_2/{stem}.{frame.image_ext}", data)
        yield add(f"label_2/{stem}.txt", labels_text(labels.get(frame.index, [])).encode())
        yield add(f"calib/{stem}.txt", calib)
        written.append(frame.index)
    manifest = {
        "session_id": session_id,
        "revision": revision,
        "difficulty": difficulty,
        "frames": written,
        "frames_without_image": [f.index for f in frames if f.image_sha is None],
        "reviewed_frames": sorted({int(i) for i in reviewed}),
        "model_versions": sorted({f.model_version for f in frames if f.model_version}),
    }
    yield add("manifest.json", json.dumps(manifest, indent=1).encode())
    tar.close()
    yield sink.drain()


_LABEL_COLOR = (60, 220, 60)  # BGR green: map labels (3D boxes)
_DETECTION_COLOR = (0, 200, 255)  # BGR orange: raw detections (2D boxes)
_CANVAS_GREY = 96

PREVIEW_MAX_SIDE = 2048
"""Longest side of a preview PNG, pixels. Larger cameras render scaled down: a 16384×16384
canvas alone would be 805 MB, a 2048×2048 one is 12.6 MB."""


def preview_camera(camera: Camera) -> Camera:
    """The camera of a frame's preview: ``camera`` scaled so its longest side ≤ PREVIEW_MAX_SIDE.

    Returns ``camera`` itself when it already fits.
    """
    scale = PREVIEW_MAX_SIDE / max(camera.width, camera.height)
    if scale >= 1.0:
        return camera
    width = max(1, round(camera.width * scale))
    height = max(1, round(camera.height * scale))
    return camera.scaled(width / camera.width, height / camera.height)


def preview_reduction(camera: Camera) -> int:
    """The largest OpenCV reduced decode (1, 2, 4 or 8) still at least the preview's size.

    Decoding a stored image with it (``decode_image(..., reduce=k)``) and resizing the rest of
    the way keeps a JPEG's decode at the preview's scale; a PNG is decoded whole either way.
    """
    view = preview_camera(camera)
    for k in (8, 4, 2):
        if camera.width // k >= view.width and camera.height // k >= view.height:
            return k
    return 1


def render_preview(
    image_bgr: np.ndarray | None,
    camera: Camera,
    detections: list[Detection],
    labels: list[Detection],
) -> bytes:
    """A PNG of the frame with raw detections (2D, orange) and map labels (3D boxes, green).

    The preview has the size of :func:`preview_camera` (the camera's size, scaled down to
    PREVIEW_MAX_SIDE for large cameras); boxes are drawn on that canvas through the scaled
    projection. A label's ``L<id>`` tag goes under its box, a detection's score above its box.

    Args:
        image_bgr: (h, w, 3) uint8 image of the frame, at the camera's size or reduced (resized
            to the preview's), or None (a grey canvas).
        camera: the session camera (detections and labels are in its pixels and frame).
        detections: the frame's raw detections.
        labels: the frame's labels at the current map revision.

    Returns:
        PNG bytes.
    """
    view = preview_camera(camera)
    size = (view.height, view.width)
    canvas: np.ndarray
    if image_bgr is None:
        canvas = np.full((*size, 3), _CANVAS_GREY, dtype=np.uint8)
    elif image_bgr.shape[:2] != size:
        canvas = cv2.resize(image_bgr, (view.width, view.height), interpolation=cv2.INTER_AREA)
    else:
        canvas = image_bgr.copy()
    sx, sy = view.width / camera.width, view.height / camera.height
    for det in detections:
        x1, y1, x2, y2 = det.bbox
        scaled = det.with_(bbox=(x1 * sx, y1 * sy, x2 * sx, y2 * sy))
        draw_box_2d(canvas, scaled, _DETECTION_COLOR, label=f"{det.score or 0:.2f}")
    for label in labels:
        text = None if label.track_id is None else f"L{label.track_id}"
        draw_box_3d(canvas, view, label, _LABEL_COLOR, thickness=2, label=text, label_at="bottom")
    ok, png = cv2.imencode(".png", canvas)
    assert ok, "PNG encoding of a uint8 BGR image cannot fail"
    return png.tobytes()
