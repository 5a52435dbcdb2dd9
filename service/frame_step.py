"""The per-frame step: a frame checked, its image decoded, its detections found, the map
advanced.

Single frames, batches, drive logs and re-runs all go through :class:`FrameStep` (the
session service around it orders the frames, commits them and answers; a re-run feeds it
the stored frames). A frame is checked in full before any work starts (:func:`check_frame`:
its pose, its detections, its image's header against the camera — no pixel decoded), so a
batch with a bad frame is refused before its first frame costs anything.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import is_rigid
from mapping.landmark_map import LandmarkMap
from service.errors import InvalidInput
from service.images import decode_image, image_size
from service.store import FrameRecord

__all__ = [
    "CheckedFrame",
    "Detected",
    "FrameInput",
    "FrameStep",
    "Prepared",
    "check_frame",
    "parse_pose",
]

_MAX_TRANSLATION = 1e7  # metres: beyond this a pose is garbage, not a drive


def parse_pose(values: Sequence[float], field: str = "T_world_cam") -> np.ndarray:
    """12 (row-major 3×4) or 16 (row-major 4×4) numbers → a rigid (4, 4) transform.

    Raises:
        InvalidInput: naming ``field`` for a wrong count, NaN/Inf or a non-rigid matrix.
    """
    array = np.asarray(values, dtype=np.float64).ravel()
    if array.size not in (12, 16):
        raise InvalidInput(f"expected 12 or 16 numbers, got {array.size}", field)
    if not np.all(np.isfinite(array)):
        raise InvalidInput("contains NaN or Inf", field)
    T = np.eye(4)
    T[: array.size // 4] = array.reshape(-1, 4)
    if not is_rigid(T, tol=1e-3):
        raise InvalidInput("not a rigid transform (R must be a rotation, last row 0 0 0 1)", field)
    if np.abs(T[:3, 3]).max() > _MAX_TRANSLATION:
        raise InvalidInput(f"translation beyond ±{_MAX_TRANSLATION:g} m", field)
    return T


@dataclass(frozen=True)
class FrameInput:
    """One frame as received.

    Attributes:
        index: frame index (≥ 0) in the session.
        timestamp: seconds.
        T_world_cam: 12 or 16 numbers (validated by :func:`parse_pose`).
        image: JPEG/PNG bytes or None.
        detections: precomputed (fleet-side) detections, or None to run the model.
    """

    index: int
    timestamp: float
    T_world_cam: Sequence[float]
    image: bytes | None = None
    detections: Sequence[Detection] | None = None


@dataclass(frozen=True)
class CheckedFrame:
    """A frame that passed :func:`check_frame` (or was read back from the store).

    Attributes:
        index, timestamp: as given.
        T_world_cam: (4, 4) rigid transform.
        image: the JPEG/PNG bytes (header checked against the camera), or None.
        image_ext: 'png' / 'jpg', or None.
        image_sha: SHA-256 of ``image``, or None.
        detections: the fleet's detections, or None: the model detects.
        request_hash: identity of the request (an identical retry is a replay).
        stored_detections: ``detections`` in their stored form (:meth:`Detection.as_dict`),
            made once for the request hash and the frame's row; None when not made.
    """

    index: int
    timestamp: float
    T_world_cam: np.ndarray
    image: bytes | None
    image_ext: str | None
    image_sha: str | None
    detections: list[Detection] | None
    request_hash: str
    stored_detections: list[dict[str, Any]] | None = None

    @classmethod
    def of_record(cls, record: FrameRecord, image: bytes | None, redetect: bool) -> CheckedFrame:
        """A stored frame, to go through the step again (a re-run): with ``redetect`` the
        model detects anew, else its stored detections are kept."""
        return cls(
            index=record.index,
            timestamp=record.timestamp,
            T_world_cam=np.asarray(record.T_world_cam, dtype=np.float64).reshape(4, 4),
            image=image,
            image_ext=record.image_ext,
            image_sha=record.image_sha,
            detections=None if redetect else [Detection.from_dict(d) for d in record.detections],
            request_hash=record.request_hash,
        )


def _request_hash(
    index: int,
    timestamp: float,
    T: np.ndarray,
    image_sha: str | None,
    stored_detections: list[dict[str, Any]] | None,
) -> str:
    # The keys are part of every stored request hash: renaming one ("pose") would turn an
    # identical retry of a frame committed before into a 409.
    payload = {
        "index": index,
        "timestamp": timestamp,
        "pose": T.ravel().tolist(),
        "image": image_sha,
        "detections": stored_detections,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def check_frame(frame: FrameInput, camera: Camera) -> CheckedFrame:
    """Validates a frame against its session camera, without decoding its image.

    Raises:
        InvalidInput: naming the field at fault (``index``, ``timestamp``, ``T_world_cam``,
            ``detections[i]``, ``image``).
    """
    if frame.index < 0:
        raise InvalidInput("must be ≥ 0", "index")
    if not np.isfinite(frame.timestamp):
        raise InvalidInput("must be finite", "timestamp")
    T_world_cam = parse_pose(frame.T_world_cam)
    for i, det in enumerate(frame.detections or ()):
        if not det.is_finite():
            raise InvalidInput("contains NaN or Inf", f"detections[{i}]")
    ext = sha = None
    if frame.image is None:
        if frame.detections is None:
            raise InvalidInput("an image is required when no detections are given", "image")
    else:  # the header's size first: a pixel bomb is never allocated
        ext, width, height = image_size(frame.image)
        if (width, height) != (camera.width, camera.height):
            raise InvalidInput(
                f"expected {camera.width}×{camera.height}, got {width}×{height}", "image"
            )
        sha = hashlib.sha256(frame.image).hexdigest()
    detections = None if frame.detections is None else list(frame.detections)
    stored = None if detections is None else [d.as_dict() for d in detections]
    return CheckedFrame(
        frame.index,
        float(frame.timestamp),
        T_world_cam,
        frame.image,
        ext,
        sha,
        detections,
        _request_hash(frame.index, frame.timestamp, T_world_cam, sha, stored),
        stored,
    )


@dataclass
class Detected:
    """A frame's detections and where they came from, with the step's stage times.

    Attributes:
        detections: what the map was given.
        source: 'model' or 'precomputed' (the fleet's).
        model_version: the model's version ('model' only).
        spans: seconds by stage: ``decode``, ``inference`` (within it ``model_run`` and
            ``inference_wait``), ``map``.
    """

    detections: list[Detection]
    source: str
    model_version: str | None = None
    spans: dict[str, float] = field(default_factory=dict)


# image → its detections by a model (the caller picks the model and its fallback)
Detect = Callable[[np.ndarray], Detected]


@dataclass(frozen=True)
class Prepared:
    """A frame ready for the map: its decoded image (or None) and its detections."""

    image: np.ndarray | None
    detected: Detected


class FrameStep:
    """decode → detect (unless the frame brings detections) → the map's ``add_frame``;
    :meth:`prepare` (decode, detect) and :meth:`advance` (the map) may run apart.

    Args:
        camera: the session's camera (images are decoded at its size).
        detect: the model's detection of an image, as :data:`Detect`.
    """

    def __init__(self, camera: Camera, detect: Detect):
        self.camera = camera
        self.detect = detect

    def __call__(
        self, landmark_map: LandmarkMap, frame: CheckedFrame, known: Detected | None = None
    ) -> Detected:
        """Advances ``landmark_map`` by ``frame``: :meth:`prepare`, then :meth:`advance`."""
        return self.advance(landmark_map, frame, self.prepare(frame, known))

    def prepare(self, frame: CheckedFrame, known: Detected | None = None) -> Prepared:
        """The frame's decoded image and its detections: the part of the step that does not
        touch the map (so a batch prepares its next frame while the map takes this one).

        Args:
            known: the frame's detections found by an earlier try of the same step (a commit
                retried on a newer map): not detected again.

        Raises:
            InvalidInput: naming ``image`` (undecodable).
        """
        t0 = time.perf_counter()
        image = None
        if frame.image is not None:
            image, _ = decode_image(frame.image, (self.camera.width, self.camera.height))
        t1 = time.perf_counter()
        if known is not None:
            detected = known
        elif frame.detections is not None:
            detected = Detected(frame.detections, "precomputed")
        else:
            assert image is not None  # check_frame: no detections without an image
            detected = self.detect(image)
            detected.spans["inference"] = time.perf_counter() - t1
        detected.spans["decode"] = t1 - t0
        return Prepared(image, detected)

    @staticmethod
    def advance(landmark_map: LandmarkMap, frame: CheckedFrame, prepared: Prepared) -> Detected:
        """The map's ``add_frame`` with a prepared frame.

        Raises:
            InvalidInput: naming ``frame`` (the map refused it).
        """
        t0 = time.perf_counter()
        detected = prepared.detected
        try:
            landmark_map.add_frame(frame.index, frame.T_world_cam, detected.detections,
                                   prepared.image)  # fmt: skip
        except ValueError as exc:
            raise InvalidInput(f"rejected by the landmark map: {exc}", "frame") from None
        detected.spans["map"] = time.perf_counter() - t0
        return detected

    @staticmethod
    def row(session_id: str, frame: CheckedFrame, detected: Detected) -> FrameRecord:
        """The frame's ``frames`` row."""
        stored = frame.stored_detections
        if stored is None or detected.detections is not frame.detections:
            stored = [d.as_dict() for d in detected.detections]
        return FrameRecord(
            session_id=session_id,
            index=frame.index,
            timestamp=frame.timestamp,
            T_world_cam=frame.T_world_cam.ravel().tolist(),
            image_sha=frame.image_sha,
            image_ext=frame.image_ext,
            detections=stored,
            source=detected.source,
            model_version=detected.model_version,
            request_hash=frame.request_hash,
            created=time.time(),
        )
