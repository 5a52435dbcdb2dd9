"""The training loop and the evaluation pass.

``train_one_epoch`` is a plain loop over a DataLoader of :func:`trainer.data.collate` batches;
``evaluate`` runs any raw-output predictor (the torch model, or an onnxruntime session) over a
:class:`trainer.data.KittiObjectDataset` in evaluation mode, decodes with the deployment decoder
(:func:`mapping.contracts.decoding.decode`) and scores with :mod:`mapping.evaluation.metrics`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from mapping.contracts.decoding import NMS_DEPTH_REL, decode
from mapping.contracts.detections import Detection
from mapping.contracts.model_spec import ModelSpec
from mapping.evaluation import metrics
from trainer.data import KittiObjectDataset, collate_eval

__all__ = [
    "DetectorEvaluation",
    "NonFiniteLossError",
    "evaluate",
    "lr_lambda",
    "torch_predictor",
    "train_one_epoch",
]


class NonFiniteLossError(FloatingPointError):
    """Training produced a NaN/Inf loss; the message holds the loss dict."""


def lr_lambda(
    total_steps: int, warmup_steps: int, schedule: str, final_frac: float
) -> Callable[[int], float]:
    """Learning-rate multiplier per step: linear warm-up, then cosine (or constant)."""
    if schedule not in ("cosine", "constant"):
        raise ValueError(f"schedule: expected 'cosine' or 'constant', got {schedule!r}")

    def factor(step: int) -> float:
        if warmup_steps > 0 and step < warmup_steps:
            return (step + 1) / warmup_steps
        if schedule == "constant":
            return 1.0
        t = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
        return final_frac + (1 - final_frac) * 0.5 * (1 + math.cos(math.pi * t))

    return factor


def train_one_epoch(
    model: torch.nn.Module,
    loader: DataLoader,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None,
    epoch: int,
    channels_last: bool = True,
    grad_clip: float = 0.0,
    progress: bool = True,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
) -> dict[str, float]:
    """One pass over ``loader``.

    Returns:
        Mean of every ``loss_*`` term over the epoch, plus ``images``, ``seconds`` and
        ``images_per_s``.

    Raises:
        NonFiniteLossError: on a NaN/Inf loss, with the loss dict in the message.
    """
    model.train()
    sums: dict[str, float] = {}
    n_batches = n_images = 0
    start = time.perf_counter()
    # A bar only on a terminal (None: tqdm checks stderr); a log file gets the epoch lines.
    bar = tqdm(
        loader,
        desc=f"epoch {epoch}",
        disable=None if progress else True,
        leave=False,
        dynamic_ncols=True,
    )
    for batch in bar:
        images = batch["image"]
        if channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        losses = model(images, batch["targets"])
        values = {k: float(v.detach()) for k, v in losses.items()}
        if not all(math.isfinite(v) for v in values.values()):
            raise NonFiniteLossError(
                f"non-finite loss at epoch {epoch}, batch {n_batches}: {values}"
            )
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        if grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        n_batches += 1
        n_images += len(images)
        for k, v in values.items():
            sums[k] = sums.get(k, 0.0) + v
        if on_step is not None:
            on_step(n_batches, values)
        if progress and (n_batches % 5 == 0 or n_batches == 1):
            elapsed = time.perf_counter() - start
            shown = {k.removeprefix("loss_"): f"{sums[k] / n_batches:.3f}" for k in sums}
            shown["img_s"] = f"{n_images / elapsed:.1f}"
            bar.set_postfix({k: shown[k] for k in sorted(shown)})  # as keywords: sorted
    seconds = time.perf_counter() - start
    out = {k: v / max(1, n_batches) for k, v in sums.items()}
    out.update(images=n_images, seconds=seconds, images_per_s=n_images / max(seconds, 1e-9))
    return out


def torch_predictor(model: torch.nn.Module, channels_last: bool = True) -> Callable:
    """A function (B, 3, H, W) float32 numpy → raw numpy, running ``model`` in eval mode."""

    def predict(images: np.ndarray) -> np.ndarray:
        model.eval()
        x = torch.from_numpy(images)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            return model(x).float().numpy()

    return predict


@dataclass
class DetectorEvaluation:
    """Detection AP over all scores, and the tables at the operating score threshold."""

    score_threshold: float
    curve: metrics.Evaluation  # predictions down to a low score (for AP)
    operating: metrics.Evaluation  # predictions ≥ score_threshold (recall, precision, tables)
    pairs: dict[str, np.ndarray] = field(default_factory=dict)  # matched pairs at the threshold
    seconds: float = 0.0

    @property
    def ap(self) -> float:
        return self.curve.ap

    def as_dict(self) -> dict:
        op = self.operating.as_dict()
        op["ap"] = self.curve.ap  # AP is a property of the whole score range
        return {
            "score_threshold": self.score_threshold,
            "ap": self.curve.ap,
            "recall": self.operating.recall,
            "precision": self.operating.precision,
            "depth": self.operating.depth,
            "viewpoint": self.operating.viewpoint,
            "operating": op,
            "images_per_s": self.operating.n_frames / max(self.seconds, 1e-9),
        }

    def markdown(self, title: str) -> str:
        op = self.operating
        op_ap = metrics.Evaluation(**{**op.__dict__, "ap": self.curve.ap})
        note = (
            f"AP over all scores (R40, 2D IoU ≥ 0.5, moderate cars); recall, precision and the "
            f"depth/viewpoint tables at score ≥ {self.score_threshold:g}.\n\n"
        )
        return op_ap.markdown(title) + "\n" + note


@torch.inference_mode()
def evaluate(
    predict: Callable[[np.ndarray], np.ndarray],
    dataset: KittiObjectDataset,
    spec: ModelSpec,
    score_threshold: float = 0.5,
    curve_threshold: float = 0.05,
    nms_iou: float = 0.5,
    batch_size: int = 8,
    num_workers: int = 0,
    progress: bool = False,
    nms_depth_rel: float | None = NMS_DEPTH_REL,
    difficulty: metrics.Difficulty = metrics.MODERATE,
) -> DetectorEvaluation:
    """Runs a predictor over an evaluation dataset and computes the paper's metrics.

    Args:
        predict: (B, 3, H, W) float32 → (B, rows, cols, K, C) raw output.
        dataset: a dataset with ``train=False``.
        spec: the model's spec.
        score_threshold: operating point for recall/precision and the depth/viewpoint tables.
        curve_threshold: lowest score kept for the AP curve.
        nms_iou: NMS overlap.
        nms_depth_rel: depth-aware NMS (:func:`mapping.contracts.decoding.nms`); None: plain 2D NMS.
        difficulty: which ground truth counts (KITTI moderate at 375 px by default; images
            at another scale need its heights scaled, see ``trainer.experiment.moderate_for``).
    """
    if dataset.train:
        raise ValueError("dataset: expected an evaluation dataset (train=False)")
    loader = DataLoader(
        dataset, batch_size=batch_size, collate_fn=collate_eval, num_workers=num_workers
    )
    curve_frames: list[tuple[list[Detection], list[Detection]]] = []
    op_frames: list[tuple[list[Detection], list[Detection]]] = []
    frame_ids: list[str] = []
    start = time.perf_counter()
    for batch in tqdm(loader, desc="eval", disable=None if progress else True, leave=False):
        raw = predict(batch["image"].numpy())
        for b, (box, frame) in enumerate(zip(batch["letterbox"], batch["frame"], strict=True)):
            dets = decode(
                raw[b], spec, frame.camera, box, curve_threshold, nms_iou,
                nms_depth_rel=nms_depth_rel,
            )  # fmt: skip
            gts = list(frame.labels)
            frame_ids.append(frame.frame_id)
            curve_frames.append((dets, gts))
            op_frames.append(([d for d in dets if (d.score or 0) >= score_threshold], gts))
    seconds = time.perf_counter() - start
    return DetectorEvaluation(
        score_threshold=score_threshold,
        curve=metrics.evaluate(curve_frames, difficulty=difficulty),
        operating=metrics.evaluate(op_frames, difficulty=difficulty),
        pairs=matched_pairs(op_frames, difficulty, frame_ids),
        seconds=seconds,
    )


def matched_pairs(
    frames: list[tuple[list[Detection], list[Detection]]],
    difficulty: metrics.Difficulty = metrics.MODERATE,
    frame_ids: list[str] | None = None,
) -> dict[str, np.ndarray]:
    """Every match of (predictions, ground truth) frames, one entry per matched car (for plots
    and car-for-car comparisons): ``car`` (``"<frame id>/<ground-truth index>"``, frame ids
    from ``frame_ids`` or the frame's position), ``gt_z``, ``pred_z``, ``gt_alpha``,
    ``pred_alpha``."""
    keys = ("car", "gt_z", "pred_z", "gt_alpha", "pred_alpha")
    out: dict[str, list] = {k: [] for k in keys}
    for f, (preds, gts) in enumerate(frames):
        name = frame_ids[f] if frame_ids is not None else str(f)
        for i, j, _ in metrics.match_frame(preds, gts, difficulty=difficulty).matches:
            out["car"].append(f"{name}/{j}")
            out["gt_z"].append(gts[j].depth)
            out["pred_z"].append(preds[i].depth)
            out["gt_alpha"].append(gts[j].alpha)
            out["pred_alpha"].append(preds[i].alpha)
    return {k: np.array(v) for k, v in out.items()}
