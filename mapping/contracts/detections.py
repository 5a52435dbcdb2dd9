"""The Detection record: one 3D object in one frame.

The same record comes from the network (through :mod:`mapping.contracts.decoding`), from fleet-side
uploads, from KITTI label and result files, and from the landmark map's reprojected labels.
Fields are KITTI's (camera frame, metres, radians, pixels), plus a score and optional
uncertainties.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, overload

import numpy as np

from mapping.geometry.boxes import box_corners, float3, float4, project_boxes
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import alpha_from_rotation_y

__all__ = ["UNKNOWN_ALPHA", "WIRE_FIELDS", "Detection", "as_arrays", "heading_known"]

# ``alpha`` of an object whose heading nobody vouches for: KITTI's "unknown" (its DontCare
# rows carry it). Such an object keeps a ``rotation_y`` (the best estimate, for drawing), but
# the metrics leave its viewpoint out and training does not learn a viewpoint from it.
UNKNOWN_ALPHA = -10.0


@overload
def heading_known(alpha: float) -> bool: ...
@overload
def heading_known(alpha: np.ndarray) -> np.ndarray: ...
@overload
def heading_known(alpha: Any) -> Any: ...  # a torch tensor: mapping does not import torch
def heading_known(alpha: Any) -> Any:
    """Whether ``alpha`` is an angle rather than :data:`UNKNOWN_ALPHA` (elementwise for numpy
    arrays and torch tensors)."""
    return abs(alpha) <= math.pi + 1e-6


def _plain(value: Any) -> Any:
    """A NumPy scalar as the Python number of the same value; anything else as it is."""
    return value.item() if isinstance(value, np.generic) else value


# The kinds of the record's fields, the one definition its two JSON forms are derived from:
# the stored form (:meth:`Detection.as_dict`: every field, values as they are) and the wire
# form (:meth:`Detection.as_wire`: :data:`WIRE_FIELDS`, JSON numbers, non-finite optionals
# as null), which the service's ``DetectionWire`` and the trainer's uploads use.
_VECTORS = frozenset({"bbox", "dims", "location"})
_OPTIONAL = frozenset({"score", "sigma_depth", "sigma_alpha"})
_INTEGERS = frozenset({"occluded"})
_TEXT = frozenset({"type"})
_NOT_ON_THE_WIRE = frozenset({"track_id", "extra"})


def _wire_vector(value: Any) -> list[float]:
    return [float(v) for v in value]


def _wire_optional(value: Any) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def _wire_converter(name: str) -> Callable[[Any], Any]:
    """How a field's value becomes its wire form (chosen by the field's kind)."""
    if name in _VECTORS:
        return _wire_vector
    if name in _OPTIONAL:
        return _wire_optional
    if name in _TEXT:
        return str
    return int if name in _INTEGERS else float


@dataclass(frozen=True)
class Detection:
    """A KITTI object (15 fields) with an optional score and uncertainties.

    Attributes:
        type: class name ("Car", "Van", "Pedestrian", "DontCare", ...).
        truncated: fraction of the object outside the image, 0..1 (-1 for DontCare).
        occluded: 0 fully visible, 1 partly, 2 largely occluded, 3 unknown (-1 for DontCare).
        alpha: observation angle, radians in [-π, π); :data:`UNKNOWN_ALPHA` where the heading
            is not vouched for (``rotation_y`` is then an unvouched estimate).
        bbox: (x1, y1, x2, y2) 2D box in camera-2 pixels.
        dims: (h, w, l) metres.
        location: (x, y, z) bottom-face centre in the camera frame, metres.
        rotation_y: heading about the camera y axis, radians in [-π, π).
        score: confidence in [0, 1] (KITTI's 16th field), None for ground truth.
        sigma_depth: predicted standard deviation of depth, metres (None if not predicted).
        sigma_alpha: predicted standard deviation of alpha, radians (None if not predicted).
        track_id: ground-truth track id (tracking labels) or landmark id (map labels).
        extra: free-form metadata (for example the map revision a label comes from).
    """

    type: str = "Car"
    truncated: float = 0.0
    occluded: int = 0
    alpha: float = 0.0
    bbox: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    dims: tuple[float, float, float] = (1.53, 1.63, 3.88)
    location: tuple[float, float, float] = (0.0, 0.0, 10.0)
    rotation_y: float = 0.0
    score: float | None = None
    sigma_depth: float | None = None
    sigma_alpha: float | None = None
    track_id: int | None = None
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def depth(self) -> float:
        """z of the box centre in the camera frame (KITTI's depth)."""
        return float(self.location[2])

    @property
    def height_px(self) -> float:
        return float(self.bbox[3] - self.bbox[1])

    def with_(self, **changes: Any) -> Detection:
        """A copy with some fields replaced."""
        return replace(self, **changes)

    def is_finite(self) -> bool:
        values = [self.truncated, self.alpha, *self.bbox, *self.dims, *self.location]
        values += [self.rotation_y] + [v for v in (self.score,) if v is not None]
        return all(math.isfinite(v) for v in values)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists, ``extra`` deep-copied).

        Field by field rather than :func:`dataclasses.asdict`, whose generic recursion is
        ≈ 20× slower: the service converts every detection of every frame. NumPy scalars
        (an ``np.int64`` track id) become the Python number of the same value.
        """
        data = {name: _plain(getattr(self, name)) for name in _FIELD_NAMES}
        for key in _VECTORS:
            data[key] = [_plain(v) for v in data[key]]
        data["extra"] = copy.deepcopy(self.extra) if self.extra else {}
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Detection:
        data = dict(data)
        for key in _VECTORS:
            if key in data:
                data[key] = tuple(map(float, data[key]))
        return cls(**data)

    def as_wire(self) -> dict[str, Any]:
        """The wire form: :data:`WIRE_FIELDS` in order, as JSON numbers (vectors as lists,
        ``occluded`` an int); a non-finite score or σ is None (JSON has no Inf)."""
        return {name: convert(getattr(self, name)) for name, convert in _WIRE_CONVERTERS}

    @classmethod
    def from_wire(cls, data: dict[str, Any]) -> Detection:
        """The detection of a wire form (:meth:`as_wire`); other keys (a label's
        ``track_id`` and ``extra``) are ignored, absent fields take their defaults."""
        return cls.from_dict({k: data[k] for k in WIRE_FIELDS if k in data})


_FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in fields(Detection))
WIRE_FIELDS: tuple[str, ...] = tuple(n for n in _FIELD_NAMES if n not in _NOT_ON_THE_WIRE)
# Each wire field with its converter, chosen once (the service converts every detection).
_WIRE_CONVERTERS = tuple((name, _wire_converter(name)) for name in WIRE_FIELDS)


def as_arrays(detections: list[Detection]) -> dict[str, np.ndarray]:
    """Stacks a frame's detections into arrays for vectorised code.

    Returns:
        dict with ``bbox`` (N, 4), ``dims`` (N, 3), ``location`` (N, 3), ``rotation_y`` (N,),
        ``alpha`` (N,), ``score`` (N,) (1 where absent), ``sigma_depth`` and ``sigma_alpha``
        (N,) (NaN where absent). N = 0 gives correctly shaped empty arrays.
    """
    n = len(detections)

    def opt(values: list[float | None]) -> np.ndarray:
        return np.array([np.nan if v is None else v for v in values], dtype=np.float64)

    return {
        "bbox": np.array([d.bbox for d in detections], dtype=np.float64).reshape(n, 4),
        "dims": np.array([d.dims for d in detections], dtype=np.float64).reshape(n, 3),
        "location": np.array([d.location for d in detections], dtype=np.float64).reshape(n, 3),
        "rotation_y": np.array([d.rotation_y for d in detections], dtype=np.float64),
        "alpha": np.array([d.alpha for d in detections], dtype=np.float64),
        "score": np.array(
            [1.0 if d.score is None else d.score for d in detections], dtype=np.float64
        ),
        "sigma_depth": opt([d.sigma_depth for d in detections]),
        "sigma_alpha": opt([d.sigma_alpha for d in detections]),
    }


def seen_box(
    camera: Camera,
    dims: Sequence[float] | np.ndarray,
    location: Sequence[float] | np.ndarray,
    rotation_y: float,
    **fields: Any,
) -> Detection | None:
    """A 3D box in the camera frame as a detection of it: its projected 2D box (near-plane
    clipped, clipped to the image) and its ``alpha``, with ``fields`` (``type`` "Car" unless
    given); None when it projects outside the image.

    Args:
        camera: camera 2 and its image size.
        dims: (h, w, l) metres.
        location: (x, y, z) bottom centre, camera frame, metres.
        rotation_y: heading, radians.
    """
    loc = float3(location)
    corners = box_corners(np.asarray(dims, dtype=np.float64), np.asarray(loc), rotation_y)[None]
    box, valid = project_boxes(camera, corners)
    if not valid[0]:
        return None
    return Detection(
        **{"type": "Car", **fields},
        alpha=float(alpha_from_rotation_y(rotation_y, loc[0], loc[2])),
        bbox=float4(box[0]),
        dims=float3(dims),
        location=loc,
        rotation_y=float(rotation_y),
    )
