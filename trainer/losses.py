"""The detector's training loss: a dict of weighted ``loss_*`` terms.

* Objectness: binary cross-entropy; positives are the assigned predictors, negatives all others
  except those whose decoded 2D box overlaps any ground-truth box by more than ``ignore_iou``
  (YOLOv2's ignore rule), and none at all in images whose labels are incomplete
  (``targets["negatives"]`` False: self-training labels leave out the cars the detector
  missed, which must not be taught as background). Both sums are divided by the number of
  positives.
* Centre offset: cross-entropy against the fractional cell offset; 2D box and size: smooth L1
  in log space.
* Depth and viewpoint carry a learned data uncertainty: ``½ σ⁻² ‖e‖² + ½ log σ²`` with
  ``log σ²`` predicted per object (``e`` = log-depth error; for viewpoint the chord error
  ‖(sin, cos) − (sin Δ, cos Δ)‖ of the residual angle). Multibin adds a bin cross-entropy and
  trains the residual of a neighbouring bin too when the angle lies near a bin boundary.
  Objects labelled with :data:`mapping.contracts.detections.UNKNOWN_ALPHA` (a map label whose heading
  the map does not vouch for) have no viewpoint term; their other terms stay.

Targets (batched, from :func:`trainer.data.collate`): the dense tensors of
:func:`trainer.coder.encode` with a leading batch axis, ``gt_boxes`` (B, M, 4) network pixels
and ``gt_valid`` (B, M) bool.
"""

from __future__ import annotations

import functools
import math
import operator

import torch
import torch.nn.functional as F

from mapping.contracts.decoding import LOGVAR_CLIP
from mapping.contracts.detections import heading_known
from mapping.contracts.model_spec import ModelSpec
from trainer.coder import _wrap, decode_boxes
from trainer.config import LossConfig

__all__ = ["box_iou", "detection_losses"]


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of (B, P, 4) and (B, M, 4) boxes → (B, P, M)."""
    lt = torch.maximum(a[:, :, None, :2], b[:, None, :, :2])
    rb = torch.minimum(a[:, :, None, 2:], b[:, None, :, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]  # (a product of two, not .prod(): 4× faster on CPU)
    wh_a = (a[..., 2:] - a[..., :2]).clamp(min=0)
    wh_b = (b[..., 2:] - b[..., :2]).clamp(min=0)
    area_a, area_b = wh_a[..., 0] * wh_a[..., 1], wh_b[..., 0] * wh_b[..., 1]
    return inter / (area_a[:, :, None] + area_b[:, None, :] - inter).clamp(min=1e-6)


def _uncertain(err_sq: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    s = logvar.clamp(-LOGVAR_CLIP, LOGVAR_CLIP)
    return 0.5 * torch.exp(-s) * err_sq + 0.5 * s


def detection_losses(
    raw: torch.Tensor,
    targets: dict[str, torch.Tensor],
    spec: ModelSpec,
    weights: LossConfig,
    ignore_iou: float = 0.6,
) -> dict[str, torch.Tensor]:
    """Loss terms of a batch.

    Args:
        raw: (B, rows, cols, K, C) network output.
        targets: see the module doc.
        spec: the model's spec.
        weights: loss weights.
        ignore_iou: overlap above which a predictor is no negative.

    Returns:
        ``loss_obj``, ``loss_noobj``, ``loss_center``, ``loss_box``, ``loss_depth``,
        ``loss_dims``, ``loss_viewpoint`` (+ ``loss_cls`` with several classes), each already
        weighted, and ``loss`` their sum; scalars.
    """
    ch = spec.channel
    pos = targets["pos"]  # (B, rows, cols, K)
    n_pos = pos.sum().clamp(min=1).to(raw.dtype)
    obj = raw[..., ch("obj")]
    with torch.no_grad():
        boxes = decode_boxes(raw.detach(), spec)  # (B, P, 4)
        gt = targets["gt_boxes"].to(boxes.dtype)
        if gt.shape[1]:
            iou = box_iou(boxes, gt).masked_fill(~targets["gt_valid"][:, None, :], 0.0)
            ignore = (iou.max(dim=-1).values > ignore_iou).view(pos.shape)
        else:
            ignore = torch.zeros_like(pos)
        neg = ~pos & ~ignore
        if "negatives" in targets:  # images with incomplete labels give no background loss
            neg &= targets["negatives"].view(-1, *([1] * (neg.dim() - 1)))
    bce = F.binary_cross_entropy_with_logits(obj, pos.to(obj.dtype), reduction="none")
    losses = {
        "loss_obj": weights.obj * bce[pos].sum() / n_pos,
        "loss_noobj": weights.noobj * bce[neg].sum() / n_pos,
    }
    p = raw[pos]  # (N, C)
    if p.shape[0] == 0:
        zero = raw.sum() * 0.0
        for name in ("center", "box", "depth", "dims", "viewpoint"):
            losses[f"loss_{name}"] = zero
        if len(spec.class_names) > 1:
            losses["loss_cls"] = zero
        losses["loss"] = functools.reduce(operator.add, losses.values())
        return losses
    center = torch.stack([p[:, ch("cx")], p[:, ch("cy")]], dim=1)
    losses["loss_center"] = (
        weights.center
        * F.binary_cross_entropy_with_logits(center, targets["t_center"][pos], reduction="none")
        .sum(1)
        .mean()
    )
    box = p[:, [ch("left"), ch("top"), ch("right"), ch("bottom")]]
    losses["loss_box"] = (
        weights.box
        * F.smooth_l1_loss(box, targets["t_box"][pos], beta=0.1, reduction="none").sum(1).mean()
    )
    depth_err = p[:, ch("depth")] - targets["t_depth"][pos]
    losses["loss_depth"] = weights.depth * _uncertain(depth_err**2, p[:, ch("logvar_depth")]).mean()
    dims = p[:, [ch("h"), ch("w"), ch("l")]]
    losses["loss_dims"] = (
        weights.dims
        * F.smooth_l1_loss(dims, targets["t_dims"][pos], beta=0.05, reduction="none").sum(1).mean()
    )
    losses["loss_viewpoint"] = weights.viewpoint * _viewpoint_loss(p, targets["t_alpha"][pos], spec)
    if len(spec.class_names) > 1:
        logits = p[:, [ch(f"cls{c}") for c in range(len(spec.class_names))]]
        losses["loss_cls"] = weights.cls * F.cross_entropy(logits, targets["t_class"][pos])
    losses["loss"] = functools.reduce(operator.add, losses.values())
    return losses


def _viewpoint_loss(p: torch.Tensor, alpha: torch.Tensor, spec: ModelSpec) -> torch.Tensor:
    """Viewpoint term for positives p (N, C) with true angles alpha (N,)."""
    ch = spec.channel
    known = heading_known(alpha)  # labels with UNKNOWN_ALPHA teach no viewpoint
    if not bool(known.all()):
        if not bool(known.any()):
            return p.sum() * 0.0
        p, alpha = p[known], alpha[known]
    logvar = p[:, ch("logvar_alpha")]
    if spec.viewpoint == "sincos":
        pred = p[:, [ch("sin"), ch("cos")]]
        true = torch.stack([torch.sin(alpha), torch.cos(alpha)], dim=1)
        return _uncertain(((pred - true) ** 2).sum(1), logvar).mean()
    nb = spec.num_bins
    centers = torch.as_tensor(spec.bin_centers(), dtype=p.dtype, device=p.device)
    diff = _wrap(alpha[:, None] - centers)  # (N, B) residual to every bin centre
    best = diff.abs().argmin(dim=1)
    logits = p[:, [ch(f"bin{b}") for b in range(nb)]]
    loss_bin = F.cross_entropy(logits, best)
    sin = p[:, [ch(f"sin{b}") for b in range(nb)]]
    cos = p[:, [ch(f"cos{b}") for b in range(nb)]]
    chord = (sin - torch.sin(diff)) ** 2 + (cos - torch.cos(diff)) ** 2  # (N, B)
    main = chord.gather(1, best[:, None])[:, 0]
    # Neighbouring bins whose centre is within 1.5 half-widths also learn their residual, so a
    # bin confusion near a boundary still decodes to a nearby angle.
    near = (diff.abs() < 1.5 * math.pi / nb).to(p.dtype)
    near.scatter_(1, best[:, None], 0.0)
    side = (chord * near).sum(1) / near.sum(1).clamp(min=1)
    return loss_bin + _uncertain(main, logvar).mean() + 0.5 * side.mean()
