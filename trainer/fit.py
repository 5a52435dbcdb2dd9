"""Training and export as library calls: ``fit(config, sources, out) -> Run``, ``export(run, …)``.

The one place where a :class:`TrainConfig` becomes a model, a loader, an optimiser and a run
directory; ``selfsup3d train`` / ``export``, fine-tuning and the experiment all call it::

    from trainer.config import get_config
    from trainer.fit import Source, export, fit

    run = fit(get_config("tiny"), ["data/source"], "runs/tiny")
    run = fit(config, [Source("data/source"), Source("data/pulled", 2.0, complete=False)],
              "runs/ft", init="runs/tiny")
    export(run, "runs/ft/model.onnx")

A run directory gets ``checkpoint.pt`` after every epoch (with the resolved config),
``config.json`` and ``metrics.jsonl``. ``resume=True`` continues the run in ``out`` from its
checkpoint and gives the same result as an uninterrupted run; it refuses (ValueError) when the
sources differ from the checkpoint's (their ``manifest.json``, file names or sizes).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import random
import sys
import time
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from trainer.checkpoint import CHECKPOINT_NAME, load_checkpoint, load_model, save_checkpoint
from trainer.config import TrainConfig
from trainer.data import (
    KittiObjectDataset,
    MixedDataset,
    MixedSampler,
    collate,
    data_fingerprint,
    kmeans_anchors,
)
from trainer.distributed import ShardedSampler, init_distributed, mean_over_ranks, shutdown
from trainer.engine import evaluate, lr_lambda, torch_predictor, train_one_epoch
from trainer.export import export as export_onnx
from trainer.export import quantize_int8
from trainer.flops import forward_flops
from trainer.model import build_model, count_parameters

__all__ = ["Run", "Source", "calibration_batches", "export", "fit"]

PathLike = str | os.PathLike


@dataclass(frozen=True)
class Source:
    """One training folder (KITTI object layout) and how it is drawn."""

    root: PathLike  # the folder
    weight: float = 1.0  # sampling weight (relative to the other sources)
    # Every car is labelled; False (self-training labels): no background loss from its images;
    # frame ids (file stems): only those frames' labels are complete (e.g. reviewed ones).
    complete: bool | Collection[str] = True


@dataclass(frozen=True)
class Run:
    """A run directory and what it was trained with."""

    dir: Path  # the run directory
    config: TrainConfig  # the resolved configuration (anchors included)

    @property
    def checkpoint(self) -> Path:
        return self.dir / CHECKPOINT_NAME

    def metrics(self) -> list[dict[str, Any]]:
        """One record per epoch (``metrics.jsonl``)."""
        path = self.dir / "metrics.jsonl"
        lines = path.read_text(encoding="utf-8").splitlines() if path.is_file() else []
        return [json.loads(line) for line in lines if line.strip()]

    @classmethod
    def from_dir(cls, path: PathLike) -> Run:
        """The run in a directory (or of a checkpoint file)."""
        path = Path(path)
        state = load_checkpoint(path)
        return cls(path if path.is_dir() else path.parent, state["config"])


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002  (legacy global state some libraries use)
    torch.manual_seed(seed)


def _worker_init(_: int) -> None:
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def _as_sources(sources: Sequence[PathLike | Source]) -> list[Source]:
    out = [s if isinstance(s, Source) else Source(s) for s in sources]
    if not out:
        raise ValueError("sources: expected at least one training folder")
    return out


def fit(
    config: TrainConfig,
    sources: Sequence[PathLike | Source],
    out: PathLike,
    *,
    init: PathLike | None = None,
    resume: bool = False,
    epoch_size: int | None = None,
    val: PathLike | None = None,
    val_every: int = 0,
    progress: bool = True,
) -> Run:
    """Trains a detector; returns its run.

    Args:
        config: the configuration (not modified). With ``init`` its network and anchors are
            replaced by the initial run's; on ``resume`` the checkpoint's configuration is used
            with ``config.optim.epochs``.
        sources: training folders (paths: weight 1, complete labels) or :class:`Source`.
        out: run directory.
        init: start from this run directory's / checkpoint's weights (fine-tuning).
        resume: continue the run in ``out`` if it has a checkpoint.
        epoch_size: images sampled per epoch (default: all, once).
        val: evaluate on this KITTI object folder after the last epoch (and every
            ``val_every`` epochs); the results go into ``metrics.jsonl``.
        val_every: see ``val`` (0: only at the end).
        progress: show a progress bar where stderr is a terminal.

    Raises:
        ValueError: bad sources or settings (DatasetError: an unusable folder), or ``resume``
            of a run trained on other data.
        NonFiniteLossError: a NaN/Inf loss.
    """
    out = Path(out)
    data = _Data.of(_as_sources(sources))
    config, state = _resumed(copy.deepcopy(config), out, data.fingerprint, resume)
    info = init_distributed()
    # Each process of a torchrun group takes its share of the cores and of every batch.
    torch.set_num_threads(max(1, config.threads // info.world))
    if config.optim.batch_size % info.world:
        raise ValueError(
            f"batch size {config.optim.batch_size} is not divisible by {info.world} processes"
        )
    _seed_everything(config.seed)  # before anything draws: k-means, weights, the data order
    config, datasets, model = _data_and_model(config, data.roots, data.complete, state, init)
    training = _Training.start(config, datasets, model, data, epoch_size, state, info,
                               progress=info.main and progress)  # fmt: skip
    if not info.main:  # the other processes of a torchrun group only compute
        for epoch in range(training.start_epoch, config.optim.epochs):
            training.run_epoch(epoch)
    else:
        _train_and_record(training, out, val, val_every)
    shutdown(info)
    return Run(out, config)


@dataclass(frozen=True)
class _Data:
    """The training folders of a run, as its checkpoint records them."""

    roots: list[str]
    weights: list[float]
    complete: list[bool | list[str]]  # per folder: a flag, or its complete frames' ids, sorted
    fingerprint: str  # of their manifests, file names and sizes (``resume`` checks it)

    @classmethod
    def of(cls, sources: list[Source]) -> _Data:
        roots = [str(s.root) for s in sources]
        return cls(roots, [float(s.weight) for s in sources],
                   [_complete(s.complete) for s in sources], data_fingerprint(roots))  # fmt: skip


def _complete(complete: bool | Collection[str]) -> bool | list[str]:
    """A :attr:`Source.complete` as the checkpoint records it."""
    if isinstance(complete, str):
        raise TypeError("complete: expected a bool or a collection of frame ids, got a str")
    return sorted(complete) if isinstance(complete, Collection) else bool(complete)


@dataclass
class _Training:
    """What one process of a run trains with: the model, its optimiser, schedule and loader."""

    config: TrainConfig
    info: Any  # trainer.distributed's process-group info
    model: torch.nn.Module  # what the step runs (DistributedDataParallel in a group)
    net: torch.nn.Module  # the module itself: what is saved, evaluated and measured
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    sampler: Any
    loader: DataLoader
    images: int  # in the mixed training set
    data: _Data
    start_epoch: int
    flops: float  # forward FLOPs per image
    progress: bool  # a progress bar where stderr is a terminal

    @classmethod
    def start(cls, config, datasets, model, data: _Data, epoch_size, state, info, *,
              progress: bool) -> _Training:  # fmt: skip
        """Builds the optimiser, schedule and loader; on resume, restores their state."""
        net = model
        if info.enabled:
            model = torch.nn.parallel.DistributedDataParallel(model)
        optim = config.optim
        optimizer = _optimizer(model, config)
        mixed = MixedDataset(datasets)
        sampler: MixedSampler | ShardedSampler = MixedSampler(
            [len(d) for d in datasets], data.weights, epoch_size, config.seed
        )
        if info.enabled:
            sampler = ShardedSampler(sampler, info)
        loader = _loader(mixed, sampler, config, optim.batch_size // info.world)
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
        return cls(config, info, model, net, optimizer, scheduler, sampler, loader, len(mixed),
                   data, start_epoch, flops, progress)  # fmt: skip

    def run_epoch(self, epoch: int) -> dict[str, float]:
        """One epoch of this process; losses averaged and images summed over the group."""
        self.sampler.set_epoch(epoch)
        stats = train_one_epoch(
            self.model,
            self.loader,
            self.optimizer,
            self.scheduler,
            epoch,
            channels_last=self.config.channels_last,
            grad_clip=self.config.optim.grad_clip,
            progress=self.progress,
        )
        stats = mean_over_ranks(self.info, stats)
        stats["images"] *= self.info.world
        stats["images_per_s"] *= self.info.world  # every process ran the same number of images
        return stats

    def checkpoint(self, epoch: int) -> dict[str, Any]:
        """The checkpoint after ``epoch``: everything ``resume`` needs."""
        d = self.data
        return {
            "config": self.config.to_dict(),
            "model": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "epoch": epoch,
            "data": d.roots,
            "data_weights": d.weights,
            "data_complete": d.complete,
            "data_fingerprint": d.fingerprint,
        }


def _train_and_record(training: _Training, out: Path, val: PathLike | None, val_every: int):
    """The main process's epochs: ``config.json``, then per epoch a ``metrics.jsonl`` record
    (with validation where due), the checkpoint and a log line."""
    config, info = training.config, training.info
    spec = config.model.spec()
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    print(
        f"train: {training.images} images from {len(training.data.roots)} dir(s), "
        f"{count_parameters(training.model):,} parameters, "
        f"{training.flops / 1e9:.2f} GFLOP/image forward, anchors {list(spec.anchors)}, "
        f"epochs {training.start_epoch}..{config.optim.epochs - 1}"
        + (f", {info.world} processes" if info.enabled else ""),
        file=sys.stderr,
    )
    val_set = KittiObjectDataset(val, spec, config.data, train=False) if val else None
    with (out / "metrics.jsonl").open("a") as log:
        for epoch in range(training.start_epoch, config.optim.epochs):
            stats = training.run_epoch(epoch)
            stats["train_gflop_per_s"] = 3.0 * training.flops * stats["images_per_s"] / 1e9
            record: dict[str, Any] = {
                "epoch": epoch,
                "lr": training.scheduler.get_last_lr()[0],
                "time": time.time(),
                **stats,
            }
            last = epoch == config.optim.epochs - 1
            if val_set is not None and (last or (val_every and (epoch + 1) % val_every == 0)):
                result = evaluate(
                    torch_predictor(training.net, config.channels_last), val_set, spec
                )
                record["val"] = result.as_dict()
            log.write(json.dumps(record) + "\n")
            log.flush()
            save_checkpoint(out / CHECKPOINT_NAME, training.checkpoint(epoch))
            print(_epoch_line(epoch, stats, record.get("val")), file=sys.stderr, flush=True)


def _resumed(
    config: TrainConfig, out: Path, fingerprint: str, resume: bool
) -> tuple[TrainConfig, dict[str, Any] | None]:
    """(config, checkpoint state): on ``resume`` of a run with a checkpoint, that checkpoint's
    config with ``config``'s epochs; else ``config`` and None."""
    if not (resume and (out / CHECKPOINT_NAME).is_file()):
        return config, None
    state = load_checkpoint(out)
    if state.get("data_fingerprint", fingerprint) != fingerprint:
        raise ValueError(
            f"resume: the training folders (--data) differ from those of "
            f"{out / CHECKPOINT_NAME} (manifest, file names or sizes); start the run in a "
            "new run directory (--out)"
        )
    epochs = config.optim.epochs
    config = state["config"]
    config.optim.epochs = epochs
    return config, state


def _data_and_model(
    config: TrainConfig,
    roots: list[str],
    complete: list[bool | list[str]],
    state: dict[str, Any] | None,
    init: PathLike | None,
) -> tuple[TrainConfig, list[KittiObjectDataset], torch.nn.Module]:
    """The training datasets and the network, with its anchors and weights: the checkpoint's
    (resume), the initial run's (``init``) or k-means anchors over the data and fresh weights.
    """
    initial = load_checkpoint(init) if state is None and init is not None else None
    if initial is not None:
        config.model = dataclasses.replace(initial["config"].model)  # same network and anchors
    spec = config.model.spec()
    datasets = [
        KittiObjectDataset(r, spec, config.data, train=True, complete=c)
        for r, c in zip(roots, complete, strict=True)
    ]
    if state is None and initial is None and config.model.anchors_from_data:
        anchors = kmeans_anchors(datasets, len(config.model.anchors))
        config.model = dataclasses.replace(config.model, anchors=anchors)
        spec = config.model.spec()
        for ds in datasets:
            ds.spec = spec
    model = build_model(config.model, config.loss)
    for source in (initial, state):
        if source is not None:
            model.load_state_dict(source["model"])
    if config.channels_last:
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # Module.to takes it; the stubs omit it
    return config, datasets, model


def _loader(mixed: MixedDataset, sampler, config: TrainConfig, batch_size: int) -> DataLoader:
    workers = config.data.num_workers
    return DataLoader(
        mixed,
        batch_size=batch_size,
        sampler=sampler,
        collate_fn=collate,
        num_workers=workers,
        persistent_workers=workers > 0,
        worker_init_fn=_worker_init if workers > 0 else None,
        # Not fork: a process that already ran onnxruntime or OpenMP (the experiment evaluates
        # between fine-tunings) can deadlock a forked worker in its first torch call.
        multiprocessing_context="forkserver" if workers > 0 else None,
        drop_last=len(sampler) >= batch_size,
    )


def _optimizer(model: torch.nn.Module, config: TrainConfig) -> torch.optim.Optimizer:
    optim = config.optim
    params = [p for p in model.parameters() if p.requires_grad]
    if optim.name == "adam":
        return torch.optim.Adam(params, lr=optim.lr, weight_decay=optim.weight_decay)
    if optim.name == "adamw":
        return torch.optim.AdamW(params, lr=optim.lr, weight_decay=optim.weight_decay)
    raise ValueError(f"optim.name: expected 'adam' or 'adamw', got {optim.name!r}")


def _epoch_line(epoch: int, stats: dict[str, float], val: dict | None) -> str:
    """The log line of one epoch: its losses, speed and (if evaluated) validation figures."""
    summary = ", ".join(
        f"{k.removeprefix('loss_')} {v:.3f}" for k, v in stats.items() if k.startswith("loss")
    )
    line = f"epoch {epoch}: {summary}; {stats['images_per_s']:.1f} img/s"
    if val is not None:
        line += (
            f"; val AP {val['ap']:.3f}, AbsRel {val['depth']['abs_rel']:.3f}, "
            f"MedErr {val['viewpoint']['med_err_deg']:.1f}°"
        )
    return line


def calibration_batches(
    roots: Sequence[PathLike], spec, count: int, seed: int = 0
) -> Iterator[np.ndarray]:
    """Yields up to ``count`` preprocessed (1, 3, H, W) images drawn evenly from ``roots``."""
    datasets = [KittiObjectDataset(r, spec, train=False) for r in roots]
    rng = np.random.default_rng(seed)
    per = max(1, count // len(datasets))
    for ds in datasets:
        for index in rng.permutation(len(ds))[:per]:
            yield ds[int(index)]["image"].numpy()[None]


def export(
    run: Run | PathLike,
    out: PathLike,
    *,
    int8: bool = False,
    calib: Sequence[PathLike] | None = None,
    calib_images: int = 200,
) -> Path:
    """Exports a run (or run directory / checkpoint) to ONNX; returns the ``.onnx`` path.

    Args:
        run: what :func:`fit` returned, or a run directory or checkpoint file.
        out: the ``.onnx`` file to write.
        int8: static INT8 (onnxruntime QDQ), calibrated on ``calib_images`` images of
            ``calib`` (default: the run's training folders).
        calib: calibration folders for ``int8``.
        calib_images: how many calibration images.
    """
    model, config, state = load_model(run.dir if isinstance(run, Run) else run)
    out = Path(out)
    fingerprint = state.get("data_fingerprint", "")
    if not int8:
        export_onnx(model, config, out, data_manifest_sha256=fingerprint)
        return out
    roots = list(calib) if calib else list(state.get("data", []))
    if not roots:
        raise ValueError(
            "int8: the run records no training folders to calibrate on (pass --calib DIR)"
        )
    fp32 = out.with_suffix(".fp32.onnx")
    export_onnx(model, config, fp32, data_manifest_sha256=fingerprint)
    quantize_int8(fp32, out, calibration_batches(roots, model.spec, calib_images))
    fp32.unlink()
    return out
