"""``selfsup3d eval``: the paper's tables for a model on a KITTI object layout directory.

``--model`` is a run directory, a checkpoint (``.pt``) or an exported ``.onnx`` model (run with
onnxruntime, decoded by the same numpy decoder the service uses). Prints the markdown tables and
writes ``eval.json``, ``eval.md`` and ``error_vs_depth.png`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mapping.contracts.decoding import NMS_DEPTH_REL
from mapping.evaluation.metrics import viewpoint_errors
from selfsup3d.command import ArgumentParser, command
from trainer.data import KittiObjectDataset
from trainer.engine import DetectorEvaluation, evaluate
from trainer.predictor import load_predictor
from trainer.report import nan_to_none

__all__ = ["main", "plot_error_vs_depth"]


def plot_error_vs_depth(result: DetectorEvaluation, path: Path, title: str) -> None:
    """Depth and viewpoint errors of matched cars against ground-truth depth (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = result.pairs
    gt, err_z = pairs["gt_z"], np.abs(pairs["pred_z"] - pairs["gt_z"])
    err_a = np.degrees(viewpoint_errors(pairs["pred_alpha"], pairs["gt_alpha"]))  # NaN: unknown
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    edges = np.arange(0, 70, 10)
    for ax, err, label in (
        (axes[0], err_z, "|depth error| (m)"),
        (axes[1], err_a, "viewpoint error (°)"),
    ):
        ax.scatter(gt, err, s=4, alpha=0.3)
        mids, meds = [], []
        for lo in edges:
            sel = (gt >= lo) & (gt < lo + 10) & np.isfinite(err)
            if sel.sum() >= 3:
                mids.append(lo + 5)
                meds.append(np.median(err[sel]))
        ax.plot(mids, meds, "r-o", label="median per 10 m")
        ax.set_xlabel("ground-truth depth (m)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="selfsup3d eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="run dir, checkpoint .pt or model .onnx")
    p.add_argument("--data", required=True, help="KITTI object layout directory")
    p.add_argument("--out", help="output directory (default: next to the model)")
    p.add_argument("--score-threshold", type=float, default=0.5)
    p.add_argument("--nms-iou", type=float, default=0.5)
    p.add_argument(
        "--nms-depth-rel", type=float, default=NMS_DEPTH_REL,
        help="depth-aware NMS: overlapping boxes further apart in depth than this fraction are "
        f"both kept (default {NMS_DEPTH_REL}; 0 or less: plain 2D NMS)",
    )  # fmt: skip
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--max-frames", type=int, help="evaluate the first N frames only")
    return p


@command("selfsup3d eval")
def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    predict, spec, what = load_predictor(args.model, args.threads)
    dataset = KittiObjectDataset(args.data, spec, train=False)
    if args.max_frames:
        dataset.frames = dataset.frames[: args.max_frames]
    result = evaluate(
        predict, dataset, spec, args.score_threshold, nms_iou=args.nms_iou,
        batch_size=args.batch_size, progress=True,
        nms_depth_rel=args.nms_depth_rel if args.nms_depth_rel > 0 else None,
    )  # fmt: skip
    model_path = Path(args.model)
    base = model_path if model_path.is_dir() else model_path.parent
    out = Path(args.out) if args.out else base / f"eval-{Path(args.data).resolve().name}"
    out.mkdir(parents=True, exist_ok=True)
    title = f"{what} on {args.data}"
    markdown = result.markdown(title)
    report = {"model": str(args.model), "data": str(args.data), **result.as_dict()}
    (out / "eval.json").write_text(json.dumps(nan_to_none(report), indent=2) + "\n")
    (out / "eval.md").write_text(markdown)
    plot_error_vs_depth(result, out / "error_vs_depth.png", title)
    print(markdown)
    print(f"wrote {out}/eval.json, eval.md, error_vs_depth.png", file=sys.stderr)
    return 0
