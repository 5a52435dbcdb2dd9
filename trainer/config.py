"""Configuration dataclasses of the detector, its training and its data, and their presets.

``TrainConfig(model=ModelConfig(...), optim=OptimConfig(...), data=DataConfig(...),
loss=LossConfig(...))`` is the whole resolved configuration; it is saved (as JSON) inside every
checkpoint and in the exported ONNX model's metadata.

Presets (:func:`get_config`):

* ``tiny`` — the CPU default: a narrow backbone (≈0.6 M parameters) with a stride-32 context
  branch fused into a stride-16 head, input 640×192 (a 1242×375 KITTI image letterboxed at
  scale 0.512), K = 8 anchor depths, Adam 1e-3 with a cosine schedule, batch 16.
* ``paper`` — the paper's network: Darknet-19 with the passthrough layer, stride 32, K = 12,
  input 1216×512: the paper's 1216×486 is **padded** (letterboxed) to the next multiple of 32,
  not cropped, so no image content is lost. Optimiser: the paper's Adam 1e-4, batch 8.

The paper's optimiser is also available alone as :data:`PAPER_OPTIM` (``--optim paper``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mapping.contracts.model_spec import ModelSpec

__all__ = [
    "KITTI_FOCAL",
    "PAPER_OPTIM",
    "PRESETS",
    "DataConfig",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "TrainConfig",
    "get_config",
    "log_spaced_anchors",
]

# fx of KITTI's camera 2 (pixels, at 1242×375); presets normalise depth to it at their scale.
KITTI_FOCAL = 721.5377
KITTI_SIZE = (1242, 375)


def log_spaced_anchors(k: int, near: float = 4.0, far: float = 60.0) -> tuple[float, ...]:
    """K anchor depths evenly spaced in log depth between ``near`` and ``far`` metres."""
    return tuple(float(x) for x in np.round(np.geomspace(near, far, k), 3))


@dataclass
class ModelConfig:
    """The network and its output coding (everything :class:`ModelSpec` holds, plus layers)."""

    backbone: str = "tiny"  # "tiny" (narrow, stride 16 + context) or "darknet19" (+ passthrough)
    width: tuple[int, ...] = (16, 32, 64, 96, 128)  # tiny: channels per stage (stride 2..32)
    input_width: int = 640  # network input width, pixels (multiple of stride)
    input_height: int = 192  # network input height, pixels (multiple of stride)
    stride: int = 16  # output cell size, input pixels
    anchors: tuple[float, ...] = log_spaced_anchors(8)  # anchor depths (m at focal_ref)
    anchors_from_data: bool = True  # replace anchors by k-means over the training depths
    focal_ref: float = KITTI_FOCAL * 0.512  # depth-normalisation focal length, network pixels
    box_ref: float = 1.0  # metres; 2D box scale of anchor k is box_ref * focal_ref / anchor_k
    viewpoint: str = "multibin"  # "multibin" (bins + residuals) or "sincos"
    num_bins: int = 4  # multibin bins
    class_names: tuple[str, ...] = ("Car",)  # classes detected
    mean_dims: tuple[tuple[float, float, float], ...] = ((1.53, 1.63, 3.88),)  # per class h,w,l
    pad_value: float = 0.5  # letterbox fill, [0, 1]

    def spec(self) -> ModelSpec:
        """The decoder's view of this model (see :mod:`mapping.contracts.decoding`)."""
        return ModelSpec(
            input_width=self.input_width,
            input_height=self.input_height,
            stride=self.stride,
            anchors=tuple(self.anchors),
            focal_ref=self.focal_ref,
            box_ref=self.box_ref,
            viewpoint=self.viewpoint,
            num_bins=self.num_bins,
            class_names=tuple(self.class_names),
            mean_dims=tuple(self.mean_dims),
            pad_value=self.pad_value,
        )


@dataclass
class OptimConfig:
    """Optimiser and schedule."""

    name: str = "adam"  # "adam" or "adamw"
    lr: float = 1e-3  # peak learning rate
    weight_decay: float = 0.0  # decoupled for adamw, L2 for adam
    batch_size: int = 16  # images per step
    epochs: int = 6  # passes over the (mixed) training set (tiny: ≈ 11–13 min at 5000 images)
    schedule: str = "cosine"  # "cosine" (to lr * final_lr_frac) or "constant"
    warmup_steps: int = 100  # linear warm-up from 0
    final_lr_frac: float = 0.02  # cosine floor as a fraction of lr
    grad_clip: float = 10.0  # max gradient norm (0 = off)


@dataclass
class DataConfig:
    """Training data, augmentation and target assignment."""

    flip_prob: float = 0.5  # horizontal flip probability
    photometric: bool = True  # brightness / contrast / saturation / noise jitter
    scale_jitter: float = 0.15  # random zoom in [1 - j, 1 + j] (changes the effective focal)
    min_height: float = 6.0  # network pixels: smaller ground truth is not a positive
    min_depth: float = 1.0  # metres: nearer ground truth is not a positive
    ignore_iou: float = 0.6  # predictions overlapping any ground truth this much are no negatives
    num_workers: int = 1  # DataLoader worker processes
    cache_images: bool = True  # keep the letterboxed uint8 images in memory


@dataclass
class LossConfig:
    """Weights of the loss terms (the model returns them as ``loss_*``)."""

    obj: float = 1.0  # objectness at the assigned predictors
    noobj: float = 1.0  # objectness of unassigned, non-ignored predictors
    center: float = 1.0  # projected-centre offset
    box: float = 1.0  # 2D box edges (log distances)
    depth: float = 1.0  # log depth with learned σ (½σ⁻²e² + ½log σ²)
    dims: float = 1.0  # log size residual
    viewpoint: float = 1.0  # viewpoint with learned σ (+ bin classification for multibin)
    cls: float = 1.0  # class (only when there is more than one class)


@dataclass
class TrainConfig:
    """Everything about a training run; saved inside checkpoints and exported models."""

    name: str = "tiny"  # preset this came from
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    seed: int = 0  # seeds Python, numpy and torch (and the data order)
    threads: int = 2  # torch.set_num_threads
    channels_last: bool = True  # NHWC memory format (≈2× faster on CPU)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError naming them."""
        parts = {"model": ModelConfig, "optim": OptimConfig, "data": DataConfig, "loss": LossConfig}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key in parts:
                kwargs[key] = _build(parts[key], value, key)
            elif key in {f.name for f in dataclasses.fields(cls)}:
                kwargs[key] = value
            else:
                raise ValueError(f"config: unknown key {key!r}")
        return cls(**kwargs)


def _build(kind: type, values: dict[str, Any], where: str):
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = set(values) - names
    if unknown:
        raise ValueError(f"config.{where}: unknown keys {sorted(unknown)}")
    out = {}
    for key, value in values.items():
        if isinstance(value, list):  # JSON lists back to tuples (nested for mean_dims)
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        out[key] = value
    return kind(**out)


PAPER_OPTIM = OptimConfig(
    name="adam", lr=1e-4, batch_size=8, epochs=60, schedule="constant", warmup_steps=0
)


def _tiny() -> TrainConfig:
    return TrainConfig(name="tiny")


def _paper() -> TrainConfig:
    scale = min(1216 / KITTI_SIZE[0], 486 / KITTI_SIZE[1])
    model = ModelConfig(
        backbone="darknet19",
        width=(),
        input_width=1216,
        input_height=512,  # 486 padded to a multiple of 32
        stride=32,
        anchors=log_spaced_anchors(12),
        focal_ref=round(KITTI_FOCAL * scale, 3),
    )
    return TrainConfig(name="paper", model=model, optim=dataclasses.replace(PAPER_OPTIM))


PRESETS = {"tiny": _tiny, "paper": _paper}


def get_config(name: str) -> TrainConfig:
    """A fresh copy of a preset (``tiny`` or ``paper``)."""
    if name not in PRESETS:
        raise ValueError(f"config: unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    config = PRESETS[name]()
    assert math.isfinite(config.model.focal_ref)
    return config
