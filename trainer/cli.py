"""``selfsup3d train``: train the detector on KITTI object layout directories.

Example::

    selfsup3d train --data data/source --config tiny --out runs/tiny
    selfsup3d train --data data/source,data/pulled --weights 1,2 --init runs/tiny --out runs/ft

The run directory gets ``checkpoint.pt`` after every epoch (with the resolved config),
``config.json`` and ``metrics.jsonl``; ``--resume`` continues a run from its checkpoint and
gives the same result as an uninterrupted run. It refuses (exit 2) when the ``--data`` folders
differ from the checkpoint's (their ``manifest.json``, file names or sizes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from trainer.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from trainer.config import PAPER_OPTIM, TrainConfig, get_config
from trainer.data import (
    DatasetError,
    KittiObjectDataset,
    MixedDataset,
    MixedSampler,
    collate,
    data_fingerprint,
    kmeans_anchors,
)
from trainer.distributed import ShardedSampler, init_distributed, mean_over_ranks, shutdown
from trainer.engine import NonFiniteLossError, evaluate, lr_lambda, torch_predictor, train_one_epoch
from trainer.model import build_model, count_parameters

__all__ = ["build_parser", "forward_flops", "main", "train"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="selfsup3d train", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="KITTI object layout dir(s), comma-separated")
    p.add_argument("--weights", help="sampling weight per --data dir, comma-separated")
    p.add_argument(
        "--complete",
        help="per --data dir, comma-separated: 1 = every car is labelled (the default), 0 = "
        "labels are incomplete (self-training labels): its images give no background loss",
    )
    p.add_argument("--config", default="tiny", help="preset: tiny (default) or paper")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--epochs", type=int, help="override the preset's epochs")
    p.add_argument("--epoch-size", type=int, help="images per epoch (default: all, once)")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument(
        "--optim",
        choices=["preset", "paper"],
        default="preset",
        help="paper = Adam 1e-4, batch 8, constant",
    )
    p.add_argument("--viewpoint", choices=["multibin", "sincos"])
    p.add_argument("--input-size", help="network input WxH (multiples of the stride), e.g. 320x96")
    p.add_argument("--seed", type=int)
    p.add_argument("--threads", type=int, help="torch threads (default: the config's)")
    p.add_argument("--workers", type=int, help="DataLoader workers")
    p.add_argument("--init", help="start from this run/checkpoint's weights (fine-tuning)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--val", help="evaluate on this dir after training (and --val-every)")
    p.add_argument("--val-every", type=int, default=0, help="evaluate every N epochs (0 = end)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _split(text: str) -> list[str]:
    return [t for t in (s.strip() for s in text.split(",")) if t]


def _resolve_config(args: argparse.Namespace) -> TrainConfig:
    config = get_config(args.config)
    if args.optim == "paper":
        config.optim = dataclasses.replace(PAPER_OPTIM)
    overrides = {"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr}
    config.optim = dataclasses.replace(
        config.optim, **{k: v for k, v in overrides.items() if v is not None}
    )
    if args.viewpoint:
        config.model = dataclasses.replace(config.model, viewpoint=args.viewpoint)
    if args.input_size:
        try:
            width, height = (int(v) for v in args.input_size.lower().split("x"))
        except ValueError:
            raise ValueError(f"--input-size: expected WxH, got {args.input_size!r}") from None
        m = config.model
        # Keep depths normalised to the preset camera's focal length at the new scale.
        scale = min(width / m.input_width, height / m.input_height)
        config.model = dataclasses.replace(
            m, input_width=width, input_height=height, focal_ref=m.focal_ref * scale
        )
        config.model.spec()  # validates the size against the stride
    if args.seed is not None:
        config.seed = args.seed
    if args.threads is not None:
        config.threads = args.threads
    if args.workers is not None:
        config.data = dataclasses.replace(config.data, num_workers=args.workers)
    return config


def forward_flops(model: torch.nn.Module, height: int, width: int) -> float:
    """Floating-point operations of one forward pass on one image (convs and matmuls)."""
    from torch.utils.flop_counter import FlopCounterMode

    was_training = model.training
    model.eval()
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model(torch.zeros(1, 3, height, width))
    model.train(was_training)
    return float(counter.get_total_flops())


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002  (legacy global state some libraries use)
    torch.manual_seed(seed)


def _worker_init(_: int) -> None:
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def train(args: argparse.Namespace) -> Path:
    """Runs training as the CLI describes; returns the run directory."""
    out = Path(args.out)
    roots = _split(args.data)
    weights = [float(w) for w in _split(args.weights)] if args.weights else [1.0] * len(roots)
    if len(weights) != len(roots):
        raise ValueError(f"--weights: expected {len(roots)} numbers (one per --data dir)")
    flags = _split(args.complete) if args.complete else ["1"] * len(roots)
    if len(flags) != len(roots) or not set(flags) <= {"0", "1"}:
        raise ValueError(f"--complete: expected {len(roots)} values of 0 or 1 (one per --data dir)")
    complete = [c == "1" for c in flags]
    state = None
    fingerprint = data_fingerprint(roots)
    if args.resume and (out / CHECKPOINT_NAME).is_file():
        state = load_checkpoint(out)
        if state.get("data_fingerprint", fingerprint) != fingerprint:
            raise ValueError(
                f"--resume: the --data folders differ from those of {out / CHECKPOINT_NAME} "
                "(manifest, file names or sizes); start the run in a new --out"
            )
        config = state["config"]
        if args.epochs is not None:
            config.optim.epochs = args.epochs
    else:
        config = _resolve_config(args)
    info = init_distributed()
    # Each process of a torchrun group takes its share of the cores and of every batch.
    torch.set_num_threads(max(1, config.threads // info.world))
    if config.optim.batch_size % info.world:
        raise ValueError(
            f"batch size {config.optim.batch_size} is not divisible by {info.world} processes"
        )
    _seed_everything(config.seed)
    init = None
    if state is None and args.init:
        init = load_checkpoint(args.init)
        config.model = dataclasses.replace(init["config"].model)  # same network and anchors
    spec = config.model.spec()
    datasets = [
        KittiObjectDataset(r, spec, config.data, train=True, complete=c)
        for r, c in zip(roots, complete, strict=True)
    ]
    if state is None and init is None and config.model.anchors_from_data:
        anchors = kmeans_anchors(datasets, len(config.model.anchors))
        config.model = dataclasses.replace(config.model, anchors=anchors)
        spec = config.model.spec()
        for ds in datasets:
            ds.spec = spec
    model = build_model(config.model, config.loss)
    if init is not None:
        model.load_state_dict(init["model"])
    if state is not None:
        model.load_state_dict(state["model"])
    if config.channels_last:
        model = model.to(memory_format=torch.channels_last)
    net = model  # the module itself: what is saved, evaluated and measured
    if info.enabled:
        model = torch.nn.parallel.DistributedDataParallel(model)
    optim = config.optim
    params = [p for p in model.parameters() if p.requires_grad]
    if optim.name == "adam":
        optimizer = torch.optim.Adam(params, lr=optim.lr, weight_decay=optim.weight_decay)
    elif optim.name == "adamw":
        optimizer = torch.optim.AdamW(params, lr=optim.lr, weight_decay=optim.weight_decay)
    else:
        raise ValueError(f"optim.name: expected 'adam' or 'adamw', got {optim.name!r}")
    mixed = MixedDataset(datasets)
    sampler = MixedSampler([len(d) for d in datasets], weights, args.epoch_size, config.seed)
    if info.enabled:
        sampler = ShardedSampler(sampler, info)
    loader = DataLoader(
        mixed,
        batch_size=optim.batch_size // info.world,
        sampler=sampler,
        collate_fn=collate,
        num_workers=config.data.num_workers,
        persistent_workers=config.data.num_workers > 0,
        worker_init_fn=_worker_init if config.data.num_workers > 0 else None,
        # Not fork: a process that already ran onnxruntime or OpenMP (the experiment evaluates
        # between fine-tunings) can deadlock a forked worker in its first torch call.
        multiprocessing_context="forkserver" if config.data.num_workers > 0 else None,
        drop_last=len(sampler) >= optim.batch_size // info.world,
    )
    steps_per_epoch = max(1, len(loader))
    schedule = lr_lambda(
        optim.epochs * steps_per_epoch, optim.warmup_steps, optim.schedule, optim.final_lr_frac
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    start_epoch = 0
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch = state["epoch"] + 1
    flops = forward_flops(net, config.model.input_height, config.model.input_width)

    def run_epoch(epoch: int) -> dict[str, float]:
        """One epoch of this process; losses averaged and images summed over the group."""
        sampler.set_epoch(epoch)
        stats = train_one_epoch(
            model,
            loader,
            optimizer,
            scheduler,
            epoch,
            channels_last=config.channels_last,
            grad_clip=optim.grad_clip,
            progress=info.main and not args.no_progress,
        )
        stats = mean_over_ranks(info, stats)
        stats["images"] *= info.world
        stats["images_per_s"] *= info.world  # every process ran the same number of images
        return stats

    if not info.main:  # the other processes of a torchrun group only compute
        for epoch in range(start_epoch, optim.epochs):
            run_epoch(epoch)
        shutdown(info)
        return out
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    print(
        f"train: {len(mixed)} images from {len(roots)} dir(s), {count_parameters(model):,} "
        f"parameters, {flops / 1e9:.2f} GFLOP/image forward, anchors {list(spec.anchors)}, "
        f"epochs {start_epoch}..{optim.epochs - 1}"
        + (f", {info.world} processes" if info.enabled else ""),
        file=sys.stderr,
    )
    log = (out / "metrics.jsonl").open("a")
    val = KittiObjectDataset(args.val, spec, config.data, train=False) if args.val else None
    for epoch in range(start_epoch, optim.epochs):
        stats = run_epoch(epoch)
        stats["train_gflop_per_s"] = 3.0 * flops * stats["images_per_s"] / 1e9
        record = {"epoch": epoch, "lr": scheduler.get_last_lr()[0], "time": time.time(), **stats}
        last = epoch == optim.epochs - 1
        if val is not None and (last or (args.val_every and (epoch + 1) % args.val_every == 0)):
            result = evaluate(torch_predictor(net, config.channels_last), val, spec)
            record["val"] = result.as_dict()
        log.write(json.dumps(record) + "\n")
        log.flush()
        save_checkpoint(
            out / CHECKPOINT_NAME,
            {
                "config": config.to_dict(),
                "model": net.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "epoch": epoch,
                "data": roots,
                "data_weights": weights,
                "data_complete": complete,
                "data_fingerprint": fingerprint,
            },
        )
        summary = ", ".join(
            f"{k.removeprefix('loss_')} {v:.3f}" for k, v in stats.items() if k.startswith("loss")
        )
        line = f"epoch {epoch}: {summary}; {stats['images_per_s']:.1f} img/s"
        if "val" in record:
            v = record["val"]
            line += (
                f"; val AP {v['ap']:.3f}, AbsRel {v['depth']['abs_rel']:.3f}, "
                f"MedErr {v['viewpoint']['med_err_deg']:.1f}°"
            )
        print(line, file=sys.stderr)
    log.close()
    shutdown(info)
    return out


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        train(args)
    except (DatasetError, ValueError, FileNotFoundError) as exc:
        print(f"selfsup3d train: {exc}", file=sys.stderr)
        return 2
    except NonFiniteLossError as exc:
        print(f"selfsup3d train: {exc}", file=sys.stderr)
        return 1
    return 0
