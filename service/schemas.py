"""Pydantic models of every request and response: the OpenAPI schema is the API contract."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Annotated, Any, Literal, cast

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    create_model,
    model_validator,
)
from pydantic_core import PydanticCustomError

from mapping.contracts.detections import WIRE_FIELDS, Detection
from mapping.geometry.camera import Camera
from mapping.map.config import FLAT_NAMES, GROUPS, MapConfig, OptionSpec, grouped, option_specs
from service.cameras import CameraInvalid, checked_camera
from service.errors import InvalidInput
from service.images import MAX_IMAGE_SIDE
from service.store import SessionRecord

__all__ = [
    "MAX_BATCH_FRAMES",
    "MAX_DETECTIONS",
    "UPLOAD_SCHEMAS",
    "CameraIn",
    "CameraOut",
    "DetectionWire",
    "ErrorBody",
    "ErrorOut",
    "FrameBatchMeta",
    "FrameBatchOut",
    "FrameInfo",
    "FrameList",
    "FrameMeta",
    "FrameOut",
    "FrameSource",
    "Health",
    "JobOut",
    "LabelOut",
    "LabelsOut",
    "MapOptions",
    "MapOut",
    "ModelList",
    "ModelOut",
    "Readiness",
    "RerunRequest",
    "SessionCreate",
    "SessionList",
    "SessionOptions",
    "SessionOut",
    "label_wire",
]


# Fleet-side detections one frame may carry. A street scene has a few dozen cars; the map
# update is linear in a frame's detections (≈ 1–4 ms each), so 256 bound a frame to ~1 s.
MAX_DETECTIONS = 256
# Frames one batch may carry (POST …/frames/batch): its work is one request's, under one
# session lock and one admission slot, so it is bounded like a frame's, 64 times over.
MAX_BATCH_FRAMES = 64
# Who found a frame's detections: the service's model, or the fleet (precomputed).
FrameSource = Literal["model", "precomputed"]
SessionKind = Literal["stream", "drive_log"]
SessionStatus = Literal["open", "processing", "closed", "failed"]


class _In(BaseModel):
    """Strict request models: unknown fields and NaN/Inf are rejected (422 naming the field)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ErrorBody(BaseModel):
    type: str = Field(description="Error class, e.g. invalid_input, not_found, too_large.")
    field: str | None = Field(description="The offending input, e.g. 'image' or 'camera.P'.")
    message: str
    correction: str | None = Field(
        default=None, description="A 409 on a correction: the later correction it conflicts with."
    )


class ErrorOut(BaseModel):
    """Every 4xx/5xx answer."""

    error: ErrorBody


class CameraIn(_In):
    """The session camera: the 3×4 projection P (KITTI P2) or the 3×3 intrinsics K.

    The schema says what the validation checks: exactly one of P and K (``oneOf``), each of
    its exact length, never null. Beyond the schema, the matrix must be a pinhole camera's
    (``service.cameras``): finite, the last row 0 0 1 (P: 0 0 1 t3, its left 3×3 block upper
    triangular), fx and fy giving a field of view of 10° to 170° across the image's longer
    side, the principal point inside the image; else a 422 on camera.P or camera.K. A camera
    of more pixels than the service's limit (default 4096×4096) is a 422 on camera.width
    (or camera.height).
    """

    model_config = ConfigDict(
        json_schema_extra={"oneOf": [{"required": ["P"]}, {"required": ["K"]}]}
    )

    # Not Optional: absent means None (the default), but an explicit null is a 422, as the
    # schema says. The lengths are checked below (the error names the camera). What the
    # type checker sees is what the attributes hold: a list, or None when absent.
    if TYPE_CHECKING:
        P: list[float] | None = None
        K: list[float] | None = None
    else:
        P: list[float] = Field(
            default=None,
            description="12 numbers, row-major 3×4.",
            json_schema_extra={"minItems": 12, "maxItems": 12},
        )
        K: list[float] = Field(
            default=None,
            description="9 numbers, row-major 3×3.",
            json_schema_extra={"minItems": 9, "maxItems": 9},
        )
    width: int = Field(gt=0, le=MAX_IMAGE_SIDE, description="Image width, pixels.")
    height: int = Field(gt=0, le=MAX_IMAGE_SIDE, description="Image height, pixels.")

    @model_validator(mode="after")
    def _one_matrix(self) -> CameraIn:
        if (self.P is None) == (self.K is None):
            raise ValueError("give exactly one of P (12 numbers) or K (9 numbers)")
        try:
            self.to_camera()
        except CameraInvalid as exc:  # named as camera.P / camera.K
            raise ValidationError.from_exception_data(
                "CameraIn",
                [{"type": PydanticCustomError("camera", "{why}", {"why": exc.message}),
                  "loc": (exc.field,), "input": getattr(self, exc.field)}],
            ) from None  # fmt: skip
        return self

    def to_camera(self) -> Camera:
        """The camera, checked (:func:`service.cameras.checked_camera`)."""
        return checked_camera(self.width, self.height, P=self.P, K=self.K)


class CameraOut(BaseModel):
    P: list[float] = Field(description="12 numbers, row-major 3×4 (KITTI P2).")
    width: int
    height: int


def _map_option(kind: Any, default: Any, spec: OptionSpec) -> tuple[Any, Any]:
    """A pydantic (type, Field) pair for one MapConfig field: strict types, its bounds."""
    numeric = {"ge": spec.ge, "le": spec.le, "gt": spec.gt}
    bounds: dict[str, Any] = {k: v for k, v in numeric.items() if v is not None}
    typed: Any  # a type expression, built at run time
    if kind is bool:
        typed = StrictBool
    elif kind is int:
        typed = Annotated[StrictInt, Field(**bounds)]
    elif kind is float:
        typed = Annotated[StrictFloat, Field(**bounds)]  # ints pass, strings do not
    elif kind == float | None:
        typed = Annotated[StrictFloat, Field(**bounds)] | None
    elif kind is str:
        typed = Literal[spec.choices]
    else:  # tuple[str, ...]: a list of class names
        name = Annotated[StrictStr, Field(min_length=1, max_length=64)]
        typed = Annotated[list[name], Field(min_length=1, max_length=spec.max_items)]
        default = list(default)
    return typed, Field(default=default, description=spec.help)


def _group_model(key: str, group: type) -> type[BaseModel]:
    """The typed options of one MapConfig group (``map.<key>``)."""
    return create_model(  # type: ignore[call-overload, no-any-return]
        f"Map{key.capitalize()}Options",
        __base__=_In,
        __doc__=" ".join((group.__doc__ or "").split()),
        **{
            name: _map_option(kind, default, spec)
            for name, kind, default, spec in option_specs(group)
        },
    )


class _MapOptionsBase(_In):
    @model_validator(mode="before")
    @classmethod
    def _flat_names(cls, data: Any) -> Any:
        """The flat names of the map's settings before they had groups (for example
        ``{"existence_labels": true}``, now ``{"existence": {"enabled": true}}``) still work."""
        if not isinstance(data, dict) or not any(k in FLAT_NAMES for k in data):
            return data
        return grouped(data)


_GROUP_MODELS = {key: _group_model(key, group) for key, group in GROUPS.items()}

if TYPE_CHECKING:  # built at run time: to the type checker, a _MapOptionsBase
    MapOptions = _MapOptionsBase
else:
    MapOptions = create_model(
        "MapOptions",
        __base__=_MapOptionsBase,
        __doc__="Landmark-map settings (mapping.map.config.MapConfig), by group: types, "
        "defaults, bounds. The flat names of earlier versions (such as existence_labels) are "
        "accepted too.",
        **{key: (model, Field(default_factory=model)) for key, model in _GROUP_MODELS.items()},
    )


class SessionOptions(_In):
    """Detector and landmark-map settings of a session: the one typed form of a session's
    options, in requests, answers and the service's own code (read from the store with
    :meth:`from_store`). Strict types: ``"score_threshold": true`` is a 422 on
    ``options.score_threshold``, not 1.0."""

    score_threshold: StrictFloat = Field(
        default=0.3, ge=0.0, le=1.0, description="Detector threshold."
    )
    nms_iou: StrictFloat = Field(default=0.5, gt=0.0, le=1.0, description="Detector NMS IoU.")
    frame_window: StrictInt | None = Field(
        default=None,
        ge=1,
        le=100000,
        description="Shorthand for map.labels.frame_window (None: as map gives it). Answers "
        "give it in map.labels.",
    )
    map: MapOptions = Field(
        default_factory=MapOptions,
        description="Landmark-map settings by group (association gates, fusion weighting, "
        "…); only the fields given change from their defaults.",
    )

    def map_config(self) -> MapConfig:
        """The session's :class:`MapConfig`: the map fields given, ``frame_window`` in them.

        Raises:
            InvalidInput: on ``options.map``, for settings the map's own checks refuse.
        """
        fields = self.map.model_dump(exclude_unset=True)
        if self.frame_window is not None:
            fields.setdefault("labels", {})["frame_window"] = self.frame_window
        try:
            return MapConfig.from_dict(fields)
        except (TypeError, ValueError, KeyError) as exc:
            raise InvalidInput(f"invalid map settings: {exc}", "options.map") from None

    def as_store(self, config: MapConfig | None = None) -> dict[str, Any]:
        """The stored form: the detector's settings and the whole map config (``config``,
        default :meth:`map_config`)."""
        config = config or self.map_config()
        return {"score_threshold": self.score_threshold, "nms_iou": self.nms_iou,
                "map": config.as_dict()}  # fmt: skip

    @classmethod
    def from_store(cls, stored: dict[str, Any]) -> SessionOptions:
        """The options of a stored session. Older stored forms load too: their map settings
        by the flat names of before the groups, a missing field at its default.

        Raises:
            InvalidInput: on ``options``, for a stored form that no longer validates.
        """
        known = {k: stored[k] for k in ("score_threshold", "nms_iou", "map") if k in stored}
        try:
            return cls.model_validate(known)
        except ValidationError as exc:
            raise InvalidInput(f"stored options do not validate: {exc}", "options") from None


class JobOut(BaseModel):
    """A session's background job: a drive log being processed or a re-run."""

    type: Literal["drive_log", "rerun"]
    model_version: str | None = Field(default=None, description="Re-runs: the model used.")
    done: int | None = Field(default=None, description="Re-runs: frames done so far.")
    total: int | None = Field(default=None, description="Re-runs: frames to do.")


class SessionCreate(_In):
    name: str = Field(default="", max_length=200)
    camera: CameraIn
    options: SessionOptions = Field(default_factory=SessionOptions)


class SessionOut(BaseModel):
    id: str
    name: str
    kind: SessionKind
    status: SessionStatus
    camera: CameraOut
    options: SessionOptions
    created: float = Field(description="Unix time, seconds.")
    updated: float
    frames: int = Field(description="Frames committed.")
    frames_expected: int | None = Field(description="Drive logs: frames in the log.")
    progress: float | None = Field(description="Background job progress in [0, 1], if any.")
    job: JobOut | None
    map_revision: int
    error: str | None

    @classmethod
    def of(cls, record: SessionRecord) -> SessionOut:
        """The answer for a stored session (its job's server paths left out)."""
        job = record.job
        progress = None
        if job and job.get("type") == "drive_log" and record.frames_expected:
            progress = min(1.0, record.frame_count / record.frames_expected)
        elif job and job.get("total"):
            progress = min(1.0, job.get("done", 0) / job["total"])
        elif record.kind == "drive_log" and record.status == "closed":
            progress = 1.0
        return cls(
            id=record.id,
            name=record.name,
            kind=cast(SessionKind, record.kind),  # a stored string, checked here
            status=cast(SessionStatus, record.status),
            camera=CameraOut(**record.camera),
            options=SessionOptions.from_store(record.options),
            created=record.created,
            updated=record.updated,
            frames=record.frame_count,
            frames_expected=record.frames_expected,
            progress=progress,
            job=JobOut.model_validate(job) if job else None,
            map_revision=record.map_revision,
            error=record.error,
        )


class SessionList(BaseModel):
    sessions: list[SessionOut]


class DetectionWire(_In):
    """One detection on the wire, in both directions: a KITTI object (15 fields), score, σ.

    The fleet's precomputed detections (``FrameMeta.detections``) and every detection the
    service answers (``FrameOut.detections``, ``FrameInfo.detections``; labels extend it as
    :class:`LabelOut`) are this one model, so a returned detection posted back as a fleet-side
    detection validates and gives the same detection. :meth:`of` and :meth:`to_detection` are
    the one mapping to and from :class:`mapping.contracts.detections.Detection`.

    The bounds are those of the input. Answers are built with :meth:`of`, unvalidated: what the
    service itself produced is not checked again. Decoded boxes are clipped to the image,
    labels' unknown heading is ``alpha`` −10 and a non-finite σ or score is answered as null,
    all inside the bounds; only a broken model's boxes (sizes beyond 100 m, locations beyond
    10 km) would not validate as input.
    """

    type: str = Field(default="Car", min_length=1, max_length=64, pattern=r"^\S+$")
    truncated: float = Field(default=0.0, ge=0.0, le=1.0)
    occluded: int = Field(default=0, ge=0, le=3)
    alpha: float = Field(
        ge=-10.0, le=10.0, description="Radians in [-π, π); −10: heading unknown (KITTI)."
    )
    bbox: list[Annotated[float, Field(ge=-1e5, le=1e5)]] = Field(
        min_length=4, max_length=4, description="x1, y1, x2, y2 pixels."
    )
    dims: list[Annotated[float, Field(gt=0.0, le=100.0)]] = Field(
        min_length=3, max_length=3, description="h, w, l metres."
    )
    location: list[Annotated[float, Field(ge=-1e4, le=1e4)]] = Field(
        min_length=3,
        max_length=3,
        description="x, y, z metres (camera frame: the bottom centre; z > 0, ahead).",
    )
    rotation_y: float = Field(ge=-10.0, le=10.0)
    score: float | None = Field(
        default=1.0, ge=0.0, le=1.0, description="Confidence; null: none (the map counts 1)."
    )
    sigma_depth: float | None = Field(default=None, gt=0.0, description="σ of depth, metres.")
    sigma_alpha: float | None = Field(default=None, gt=0.0, description="σ of alpha, radians.")

    @model_validator(mode="after")
    def _sane(self) -> DetectionWire:
        if self.bbox[2] < self.bbox[0] or self.bbox[3] < self.bbox[1]:
            raise ValueError("bbox: expected x1 <= x2 and y1 <= y2")
        if self.location[2] <= 0.0:  # a camera sees nothing behind it (camera frame, z ahead)
            raise ValueError(
                f"location: z (depth ahead of the camera) must be > 0, got {self.location[2]}"
            )
        return self

    @classmethod
    def of(cls, det: Detection) -> DetectionWire:
        """The wire form of ``det`` (not validated: see the class docstring)."""
        return cls.model_construct(**det.as_wire())

    def to_detection(self) -> Detection:
        return Detection.from_wire({name: getattr(self, name) for name in WIRE_FIELDS})


def _finite(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


class LabelOut(DetectionWire):
    """A map label: a :class:`DetectionWire` plus ``track_id`` (the landmark id) and ``extra``
    (revision, n_obs, …)."""

    track_id: int | None
    origin: Literal["machine", "human", "interpolated"] = Field(
        default="machine",
        description="machine: the map's; human: a box a person set (a pinned parked car, a "
        "keyframe, a car a person added); interpolated: between a person's keyframes.",
    )
    corrections: list[str] = Field(default=[], description="Ids of the corrections behind it.")
    extra: dict[str, Any]

    @classmethod
    def of(cls, det: Detection) -> LabelOut:
        return cls.model_construct(**label_wire(det))


def label_wire(det: Detection) -> dict[str, Any]:
    """A map label's :class:`LabelOut` fields, in order, as JSON-ready values: its wire
    form, ``track_id``, ``origin``, ``corrections`` and ``extra`` (non-finite numbers null)."""
    return {
        **det.as_wire(),
        "track_id": None if det.track_id is None else int(det.track_id),
        "origin": det.extra.get("origin", "machine"),
        "corrections": list(det.extra.get("corrections", ())),
        "extra": _json_safe(det.extra),
    }


def _json_safe(value: Any) -> Any:
    """Replaces non-finite floats (invalid JSON) with None, recursively."""
    if isinstance(value, float):
        return _finite(value)
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return _json_safe(value.item())
    return value


class FrameMeta(_In):
    """The metadata part of a frame upload (the ``meta`` form field, JSON)."""

    index: int = Field(ge=0, le=10**9, description="Frame index in the session.")
    timestamp: float = Field(default=0.0, description="Seconds.")
    T_world_cam: list[float] = Field(
        min_length=12, max_length=16, description="12 (3×4) or 16 (4×4) numbers, row-major."
    )
    detections: list[DetectionWire] | None = Field(
        default=None,
        max_length=MAX_DETECTIONS,
        description="Precomputed (fleet-side) detections; when given the model is not run "
        "and the image is optional. At most MAX_DETECTIONS: a frame's map update costs about "
        "1–4 ms per accepted detection, so the cap bounds a frame's cost.",
    )


class FrameOut(BaseModel):
    session_id: str
    index: int
    revision: int = Field(description="Map revision the labels reflect.")
    source: FrameSource
    model_version: str | None
    replayed: bool = Field(description="True when this repeats an already committed request.")
    detections: list[DetectionWire]
    labels: list[LabelOut]
    labels_deferred: bool = Field(
        default=False,
        description="True: the session's map options (existence.enabled) make labels cost "
        "more the longer the session, so they are not computed with each frame; ask for them "
        "with GET …/frames/{index}/labels (computed once per map revision).",
    )


class FrameBatchMeta(_In):
    """The ``meta`` part of a batch upload (JSON): the batch's frames, in order."""

    frames: list[FrameMeta] = Field(
        min_length=1,
        max_length=MAX_BATCH_FRAMES,
        description="At most MAX_BATCH_FRAMES frames of the session, as many as the query's "
        "count; the image of frames[i] (optional with detections) is the part named "
        "'frames[i].image'.",
    )


class FrameBatchOut(BaseModel):
    session_id: str
    frames: list[FrameOut] = Field(description="Each frame's answer, in the batch's order.")


def _json_part(model: str, description: str) -> dict[str, Any]:
    ref = {"$ref": f"#/components/schemas/{model}"}
    return {"type": "string", "minLength": 2, "contentMediaType": "application/json",
            "contentSchema": ref, "description": description}  # fmt: skip


_IMAGE_PART = {"type": "string", "format": "binary", "description": "JPEG or PNG."}

# The multipart bodies of the frame uploads, as OpenAPI components (the routes read their
# bodies themselves, after admission: see service.uploads).
UPLOAD_SCHEMAS: dict[str, dict[str, Any]] = {
    "FrameUpload": {
        "title": "FrameUpload",
        "description": "The multipart body of POST …/frames: meta (JSON FrameMeta) and, "
        "optionally with fleet-side detections, the image.",
        "type": "object",
        "properties": {
            "meta": _json_part(
                "FrameMeta",
                "JSON: {index, timestamp, T_world_cam (12 or 16 numbers), detections "
                "(optional, precomputed)} — see FrameMeta.",
            ),
            "image": _IMAGE_PART,
        },
        "required": ["meta"],
        "additionalProperties": False,
    },
    "FrameBatchUpload": {
        "title": "FrameBatchUpload",
        "description": "The multipart body of POST …/frames/batch: meta (JSON FrameBatchMeta) "
        "and one part per image, named frames[i].image for the meta's frames[i].",
        "type": "object",
        "properties": {
            "meta": _json_part("FrameBatchMeta", "JSON: {frames: [FrameMeta, …]}."),
        },
        "patternProperties": {r"^frames\[[0-9]+\]\.image$": _IMAGE_PART},
        "required": ["meta"],
        "additionalProperties": False,
    },
}


class FrameInfo(BaseModel):
    session_id: str
    index: int
    timestamp: float
    T_world_cam: list[float]
    has_image: bool
    source: FrameSource
    model_version: str | None
    detections: list[DetectionWire]


class FrameList(BaseModel):
    session_id: str
    indices: list[int]


class LabelsOut(BaseModel):
    session_id: str
    index: int
    revision: int
    labels: list[LabelOut]


class MapOut(BaseModel):
    session_id: str
    revision: int
    landmarks: list[dict[str, Any]]

    @classmethod
    def of(cls, session_id: str, revision: int, landmarks: list[dict[str, Any]]) -> MapOut:
        return cls(session_id=session_id, revision=revision, landmarks=_json_safe(landmarks))


class ModelOut(BaseModel):
    version: str = Field(description="Content address: first 16 hex digits of the SHA-256.")
    name: str
    sha256: str
    size: int
    created: float
    active: bool
    shared: bool = Field(description="True for the builtin model, visible to every tenant.")
    failure: str | None = Field(
        default=None,
        description="Why the model was marked failed at run time (it can no longer be "
        "activated; tenants that had it active went back to their previous model); null: "
        "it has not failed.",
    )


class ModelList(BaseModel):
    active: str | None
    models: list[ModelOut]


class RerunRequest(_In):
    model_version: str | None = Field(
        default=None, max_length=64, description="Model to re-run with (default: active)."
    )


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    ready: bool
    model_version: str | None
    reason: str | None
