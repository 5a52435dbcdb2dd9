"""The ONNX contract: what the network takes and gives, and :class:`ModelSpec`, every constant
needed to feed it and decode its output, stored as ONNX ``metadata_props``
(:meth:`ModelSpec.as_metadata` / :meth:`ModelSpec.from_metadata`).

:mod:`trainer.export` writes it, :mod:`mapping.contracts.decoding` reads it.

* Input ``image``: float32 ``(N, 3, H, W)``, RGB, values in [0, 1], the original image
  *letterboxed* into ``W × H``: scaled by one factor ``s`` (the largest that fits), centred, the
  rest filled with ``pad_value``. :func:`preprocess` does exactly this. Mean/std normalisation is
  inside the network.
* Output ``raw``: float32 ``(N, H / stride, W / stride, K, C)`` (layout ``NHWKC``): for every grid
  cell (row ``i``, column ``j``) and every anchor depth ``k`` one predictor of ``C`` raw
  (pre-activation) numbers, in the order :attr:`ModelSpec.channels`:

  ============== ================================================================================
  ``obj``        objectness logit; score = sigmoid(obj) (× the best class probability)
  ``cx, cy``     projected 3D-centre offset in the cell: u = (j + sigmoid(cx)) · stride, same for v
  ``left ...``   2D box edges as distances from (u, v): ``left = exp(t) · ref_k`` (also ``top``,
                 ``right``, ``bottom``), ``ref_k = box_ref · focal_ref / anchor_k`` pixels
  ``depth``      ``z_norm = anchor_k · exp(t)``: the depth the object would have seen through a
                 camera of focal length ``focal_ref`` (pixels). The true depth is
                 ``z = z_norm · f / focal_ref`` with ``f`` = the camera's fx after letterboxing,
                 so one network serves cameras of any focal length.
  ``logvar_depth`` log σ² of ``log z`` (so σ_z ≈ z · exp(logvar / 2))
  ``h, w, l``    3D size: ``mean_dims[class] · exp(t)``
  ``logvar_alpha`` log σ² of the viewpoint error (radians², chord approximation)
  viewpoint      ``multibin``: ``num_bins`` bin logits ``bin0..`` then per bin a (sin, cos) residual
                 ``sin0, cos0, ...``; bin b is centred at ``2πb / num_bins``; α = centre of the best
                 bin + atan2(sin, cos). ``sincos``: α = atan2(sin, cos).
  classes        ``cls0..``: class logits (only when there is more than one class)
  ============== ================================================================================

* ``alpha`` becomes ``rotation_y = alpha + atan2(x, z)`` through the ray of the decoded location.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from mapping.geometry.transforms import wrap_angle

_T = TypeVar("_T")

SPEC_VERSION = "1"
BASE_CHANNELS = (
    "obj",
    "cx",
    "cy",
    "left",
    "top",
    "right",
    "bottom",
    "depth",
    "logvar_depth",
    "h",
    "w",
    "l",
    "logvar_alpha",
)
VIEWPOINT_ENCODINGS = ("multibin", "sincos")


def viewpoint_channels(encoding: str, num_bins: int) -> tuple[str, ...]:
    """Names of the viewpoint channels of an encoding (see the module doc)."""
    if encoding == "multibin":
        if num_bins < 2:
            raise ValueError(f"num_bins: multibin needs at least 2 bins, got {num_bins}")
        bins = tuple(f"bin{b}" for b in range(num_bins))
        return bins + tuple(f"{t}{b}" for b in range(num_bins) for t in ("sin", "cos"))
    if encoding == "sincos":
        return ("sin", "cos")
    raise ValueError(f"viewpoint: expected one of {VIEWPOINT_ENCODINGS}, got {encoding!r}")


@dataclass(frozen=True)
class ModelSpec:
    """Everything needed to feed the network and decode its output.

    Attributes:
        input_width, input_height: network input size, pixels (multiples of ``stride``).
        stride: output cell size in input pixels.
        anchors: (K,) anchor depths, metres at ``focal_ref``, ascending.
        focal_ref: reference focal length (pixels) that depths are normalised to.
        box_ref: size (metres) that sets the 2D box scale of anchor k: box_ref·focal_ref/anchor_k px.
        viewpoint: ``"multibin"`` or ``"sincos"``.
        num_bins: number of viewpoint bins (multibin; ignored for sincos).
        class_names: detected classes, e.g. ("Car",).
        mean_dims: per class (h, w, l) in metres, the 3D size prior.
        pad_value: letterbox fill value in [0, 1].
        input_name, output_name: ONNX tensor names.
        version: the contract version (:data:`SPEC_VERSION`).
    """

    input_width: int
    input_height: int
    stride: int
    anchors: tuple[float, ...]
    focal_ref: float
    box_ref: float = 1.0
    viewpoint: str = "multibin"
    num_bins: int = 4
    class_names: tuple[str, ...] = ("Car",)
    mean_dims: tuple[tuple[float, float, float], ...] = ((1.53, 1.63, 3.88),)
    pad_value: float = 0.5
    input_name: str = "image"
    output_name: str = "raw"
    version: str = SPEC_VERSION

    def __post_init__(self) -> None:
        object.__setattr__(self, "anchors", tuple(float(a) for a in self.anchors))
        object.__setattr__(self, "class_names", tuple(str(c) for c in self.class_names))
        object.__setattr__(
            self, "mean_dims", tuple(tuple(float(x) for x in d) for d in self.mean_dims)
        )
        if self.stride <= 0 or self.input_width % self.stride or self.input_height % self.stride:
            raise ValueError(
                f"input size {self.input_width}×{self.input_height} is not a multiple of "
                f"stride {self.stride}"
            )
        if not self.anchors or any(a <= 0 for a in self.anchors):
            raise ValueError(f"anchors: expected positive depths, got {self.anchors}")
        if list(self.anchors) != sorted(self.anchors):
            raise ValueError(f"anchors: expected ascending depths, got {self.anchors}")
        if self.focal_ref <= 0 or self.box_ref <= 0:
            raise ValueError(
                f"focal_ref, box_ref: expected > 0, got {self.focal_ref}, {self.box_ref}"
            )
        if not self.class_names or len(self.mean_dims) != len(self.class_names):
            raise ValueError(
                f"mean_dims: expected one (h, w, l) per class {self.class_names}, "
                f"got {len(self.mean_dims)}"
            )
        if any(len(d) != 3 or min(d) <= 0 for d in self.mean_dims):
            raise ValueError(
                f"mean_dims: expected positive (h, w, l) triples, got {self.mean_dims}"
            )
        viewpoint_channels(self.viewpoint, self.num_bins)  # validates the encoding

    # -- layout ---------------------------------------------------------------------------------

    @property
    def num_anchors(self) -> int:
        return len(self.anchors)

    @property
    def grid(self) -> tuple[int, int]:
        """(rows, columns) of the output grid."""
        return self.input_height // self.stride, self.input_width // self.stride

    @property
    def channels(self) -> tuple[str, ...]:
        classes = tuple(f"cls{c}" for c in range(len(self.class_names)))
        return (
            BASE_CHANNELS
            + viewpoint_channels(self.viewpoint, self.num_bins)
            + (classes if len(classes) > 1 else ())
        )

    @property
    def num_channels(self) -> int:
        return len(self.channels)

    def channel(self, name: str) -> int:
        """Index of a channel in the last axis of ``raw``."""
        return self.channels.index(name)

    @property
    def output_shape(self) -> tuple[int, int, int, int]:
        """Shape of one image's output: (rows, columns, K, C)."""
        rows, cols = self.grid
        return rows, cols, self.num_anchors, self.num_channels

    def bin_centers(self) -> np.ndarray:
        """(num_bins,) viewpoint bin centres, radians in [-π, π)."""
        return wrap_angle(2.0 * np.pi * np.arange(self.num_bins) / self.num_bins)

    # -- metadata -------------------------------------------------------------------------------

    def as_metadata(self) -> dict[str, str]:
        """String key → string value pairs for ONNX ``metadata_props``."""
        return {
            "spec_version": self.version,
            "input_name": self.input_name,
            "output_name": self.output_name,
            "input_width": str(self.input_width),
            "input_height": str(self.input_height),
            "stride": str(self.stride),
            "anchors": json.dumps(list(self.anchors)),
            "focal_ref": repr(float(self.focal_ref)),
            "box_ref": repr(float(self.box_ref)),
            "viewpoint": self.viewpoint,
            "num_bins": str(self.num_bins),
            "class_names": json.dumps(list(self.class_names)),
            "mean_dims": json.dumps([list(d) for d in self.mean_dims]),
            "pad_value": repr(float(self.pad_value)),
            "layout": "NHWKC",
            "channels": json.dumps(list(self.channels)),
        }

    @classmethod
    def from_metadata(cls, meta: dict[str, str]) -> ModelSpec:
        """Reads a spec back; raises ValueError naming a missing or malformed key."""

        def get(key: str) -> str:
            if key not in meta:
                raise ValueError(f"model metadata: missing key {key!r}")
            return meta[key]

        def parse(key: str, convert: Callable[[str], _T]) -> _T:
            text = get(key)
            try:
                return convert(text)
            except (ValueError, TypeError, json.JSONDecodeError) as exc:
                raise ValueError(f"model metadata: key {key!r}: cannot parse {text!r}") from exc

        if get("spec_version") != SPEC_VERSION:
            raise ValueError(
                f"model metadata: key 'spec_version': expected {SPEC_VERSION!r}, "
                f"got {meta['spec_version']!r}"
            )
        if get("layout") != "NHWKC":
            raise ValueError(
                f"model metadata: key 'layout': expected 'NHWKC', got {meta['layout']!r}"
            )
        spec = cls(
            input_width=parse("input_width", int),
            input_height=parse("input_height", int),
            stride=parse("stride", int),
            anchors=tuple(parse("anchors", json.loads)),
            focal_ref=parse("focal_ref", float),
            box_ref=parse("box_ref", float),
            viewpoint=get("viewpoint"),
            num_bins=parse("num_bins", int),
            class_names=tuple(parse("class_names", json.loads)),
            mean_dims=tuple(tuple(d) for d in parse("mean_dims", json.loads)),
            pad_value=parse("pad_value", float),
            input_name=get("input_name"),
            output_name=get("output_name"),
        )
        if tuple(parse("channels", json.loads)) != spec.channels:
            raise ValueError(
                f"model metadata: key 'channels': {meta['channels']} does not match the layout "
                f"implied by the other keys {list(spec.channels)}"
            )
        return spec
