"""What leaves the service as files: the KITTI object-layout dataset archive and PNG previews."""

from __future__ import annotations

import io
import json
import tarfile
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np

from mapping.detections import Detection
from mapping.drawing import draw_box_2d, draw_box_3d
from mapping.geometry import Camera
from mapping.kitti import format_object_line, write_calib_file
from service.store import FrameRecord

__all__ = ["calib_text", "dataset_tar", "labels_text", "render_preview"]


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

    def write(self, data) -> int:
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
) -> Iterator[bytes]:
    """Streams a session's labeled dataset as a tar in KITTI object layout.

    ``image_2/NNNNNN.{png,jpg}``, ``label_2/NNNNNN.txt``, ``calib/NNNNNN.txt`` for every frame
    that has an image, plus ``manifest.json`` (session, map revision, frames, model versions).
    One member at a time is produced, so memory does not grow with the dataset.

    Args:
        session_id: the session (written to the manifest).
        revision: the map revision of ``labels``.
        camera: the session camera.
        frames: the session's frames in index order.
        labels: frame index → labels at ``revision``.
        images: (frame, image bytes) for the frames with an image, lazily read.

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
        "frames": written,
        "frames_without_image": [f.index for f in frames if f.image_sha is None],
        "model_versions": sorted({f.model_version for f in frames if f.model_version}),
    }
    yield add("manifest.json", json.dumps(manifest, indent=1).encode())
    tar.close()
    yield sink.drain()


_LABEL_COLOR = (60, 220, 60)  # BGR green: map labels (3D boxes)
_DETECTION_COLOR = (0, 200, 255)  # BGR orange: raw detections (2D boxes)


def render_preview(
    image_bgr: np.ndarray | None,
    camera: Camera,
    detections: list[Detection],
    labels: list[Detection],
) -> bytes:
    """A PNG of the frame with raw detections (2D, orange) and map labels (3D boxes, green).

    Args:
        image_bgr: (H, W, 3) uint8 image, or None (a grey canvas of the camera's size).
        camera: the session camera.
        detections: the frame's raw detections.
        labels: the frame's labels at the current map revision.

    Returns:
        PNG bytes.
    """
    if image_bgr is None:
        canvas = np.full((camera.height, camera.width, 3), 96, dtype=np.uint8)
    else:
        canvas = image_bgr.copy()
    for det in detections:
        draw_box_2d(canvas, det, _DETECTION_COLOR, label=f"{det.score or 0:.2f}")
    for label in labels:
        text = None if label.track_id is None else f"L{label.track_id}"
        draw_box_3d(canvas, camera, label, _LABEL_COLOR, thickness=2, label=text)
    ok, png = cv2.imencode(".png", canvas)
    assert ok, "PNG encoding of a uint8 BGR image cannot fail"
    return png.tobytes()
