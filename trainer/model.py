"""The anchor-distance detector: backbones and the YOLOv2-style head.

``Detector(config)(image)`` maps a float32 ``(B, 3, H, W)`` RGB image in [0, 1] (mean/std
normalisation is inside) to the raw output ``(B, H/stride, W/stride, K, C)`` described in
:mod:`mapping.contracts.decoding`. With ``targets`` it returns the ``loss_*`` dict of
:func:`trainer.losses.detection_losses` instead.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from trainer.config import LossConfig, ModelConfig

__all__ = ["Darknet19", "Detector", "TinyBackbone", "build_model", "count_parameters"]

# ImageNet statistics (RGB), applied inside the network so the ONNX input stays in [0, 1].
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


class ConvBNAct(nn.Sequential):
    """Conv (no bias) → BatchNorm → LeakyReLU(0.1), 'same' padding."""

    def __init__(self, c_in: int, c_out: int, k: int = 3, stride: int = 1):
        super().__init__(
            nn.Conv2d(c_in, c_out, k, stride, padding=k // 2, bias=False),
            nn.BatchNorm2d(c_out),
            nn.LeakyReLU(0.1, inplace=True),
        )


class TinyBackbone(nn.Module):
    """A narrow backbone: five stride-2 stages; stride-32 context fused into stride 16.

    Args:
        width: channels of the five stages (strides 2, 4, 8, 16, 32).

    Output: (B, width[4], H/16, W/16).
    """

    def __init__(self, width: tuple[int, ...]):
        super().__init__()
        if len(width) != 5:
            raise ValueError(f"width: expected 5 stage widths, got {width}")
        c1, c2, c3, c4, c5 = width
        self.stage16 = nn.Sequential(
            ConvBNAct(3, c1, 3, 2),
            ConvBNAct(c1, c2, 3, 2),
            ConvBNAct(c2, c2, 3),
            ConvBNAct(c2, c3, 3, 2),
            ConvBNAct(c3, c3, 3),
            ConvBNAct(c3, c4, 3, 2),
            ConvBNAct(c4, c4 // 2 + c4 // 4, 1),
            ConvBNAct(c4 // 2 + c4 // 4, c4, 3),
        )
        self.stage32 = nn.Sequential(ConvBNAct(c4, c5, 3, 2), ConvBNAct(c5, c5, 3))
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.fuse = ConvBNAct(c4 + c5, c5, 3)
        self.out_channels = c5
        self.stride = 16

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f16 = self.stage16(x)
        f32 = self.stage32(f16)
        return self.fuse(torch.cat([f16, self.up(f32)], dim=1))


class Darknet19(nn.Module):
    """Darknet-19 (YOLOv2) with the passthrough layer; output (B, 1024, H/32, W/32)."""

    def __init__(self):
        super().__init__()
        pool = nn.MaxPool2d(2, 2)
        self.to16 = nn.Sequential(
            ConvBNAct(3, 32),
            pool,
            ConvBNAct(32, 64),
            pool,
            ConvBNAct(64, 128),
            ConvBNAct(128, 64, 1),
            ConvBNAct(64, 128),
            pool,
            ConvBNAct(128, 256),
            ConvBNAct(256, 128, 1),
            ConvBNAct(128, 256),
            pool,
            ConvBNAct(256, 512),
            ConvBNAct(512, 256, 1),
            ConvBNAct(256, 512),
            ConvBNAct(512, 256, 1),
            ConvBNAct(256, 512),
        )
        self.to32 = nn.Sequential(
            nn.MaxPool2d(2, 2),
            ConvBNAct(512, 1024),
            ConvBNAct(1024, 512, 1),
            ConvBNAct(512, 1024),
            ConvBNAct(1024, 512, 1),
            ConvBNAct(512, 1024),
            ConvBNAct(1024, 1024),
            ConvBNAct(1024, 1024),
        )
        self.passthrough = ConvBNAct(512, 64, 1)
        self.fuse = ConvBNAct(1024 + 256, 1024)
        self.out_channels = 1024
        self.stride = 32

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f16 = self.to16(x)
        f32 = self.to32(f16)
        reorg = nn.functional.pixel_unshuffle(self.passthrough(f16), 2)  # (B, 256, H/32, W/32)
        return self.fuse(torch.cat([reorg, f32], dim=1))


class Detector(nn.Module):
    mean: torch.Tensor  # buffers (registered in __init__)
    std: torch.Tensor
    """Backbone + 1×1 head emitting K predictors of C channels per cell."""

    def __init__(self, config: ModelConfig, loss_config: LossConfig | None = None):
        super().__init__()
        self.config = config
        self.spec = config.spec()
        self.loss_config = loss_config or LossConfig()
        self.backbone: TinyBackbone | Darknet19
        if config.backbone == "tiny":
            self.backbone = TinyBackbone(tuple(config.width))
        elif config.backbone == "darknet19":
            self.backbone = Darknet19()
        else:
            raise ValueError(f"backbone: expected 'tiny' or 'darknet19', got {config.backbone!r}")
        if self.backbone.stride != config.stride:
            raise ValueError(
                f"stride: backbone {config.backbone!r} has stride {self.backbone.stride}, "
                f"config says {config.stride}"
            )
        k, c = self.spec.num_anchors, self.spec.num_channels
        self.head = nn.Conv2d(self.backbone.out_channels, k * c, 1)
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1), persistent=False)
        self._init_head()

    def _init_head(self) -> None:
        k, c = self.spec.num_anchors, self.spec.num_channels
        nn.init.normal_(self.head.weight, std=0.01)
        bias = torch.zeros(k, c)
        bias[:, self.spec.channel("obj")] = -math.log(99.0)  # prior objectness 0.01
        if self.spec.viewpoint == "multibin":
            for b in range(self.spec.num_bins):
                bias[:, self.spec.channel(f"cos{b}")] = 1.0  # residual 0 at init
        else:
            bias[:, self.spec.channel("cos")] = 0.1
        assert self.head.bias is not None  # Conv2d(bias=True)
        with torch.no_grad():
            self.head.bias.copy_(bias.view(-1))

    def forward(self, image: torch.Tensor, targets: dict[str, torch.Tensor] | None = None):
        """image: (B, 3, H, W) RGB in [0, 1] (float) or 0–255 (uint8, training batches) → raw
        (B, rows, cols, K, C), or the loss dict."""
        if image.dtype == torch.uint8:
            image = image.float().mul_(1.0 / 255.0)
        x = (image - self.mean) / self.std
        y = self.head(self.backbone(x))  # (B, K*C, rows, cols)
        b, _, rows, cols = y.shape
        k, c = self.spec.num_anchors, self.spec.num_channels
        raw = y.view(b, k, c, rows, cols).permute(0, 3, 4, 1, 2)  # (B, rows, cols, K, C)
        raw = raw.contiguous()
        if targets is None:
            return raw
        from trainer.losses import detection_losses

        return detection_losses(raw, targets, self.spec, self.loss_config)


def build_model(config: ModelConfig, loss_config: LossConfig | None = None) -> Detector:
    """The one place that maps a ModelConfig to a network."""
    return Detector(config, loss_config)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
