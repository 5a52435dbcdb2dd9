"""Floating-point operations of the detector (for GFLOP/s figures next to images/s)."""

from __future__ import annotations

import torch

__all__ = ["forward_flops"]


def forward_flops(model: torch.nn.Module, height: int, width: int) -> float:
    """Floating-point operations of one forward pass on one image (convs and matmuls)."""
    from torch.utils.flop_counter import FlopCounterMode

    was_training = model.training
    model.eval()
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model(torch.zeros(1, 3, height, width))
    model.train(was_training)
    return float(counter.get_total_flops())
