"""Fine-tuning on labels pulled from the labeling service, mixed with the original labeled set.

One code path for ``selfsup3d finetune`` and the self-training experiment: pull each session's
KITTI object-layout dataset over HTTP, then train (:func:`trainer.fit.fit`) from an initial run
on the mix.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from service.client import Client
from trainer.checkpoint import CHECKPOINT_NAME
from trainer.config import TrainConfig, get_config
from trainer.fit import Run, Source, fit

__all__ = ["FinetuneConfig", "finetune", "label_sources", "pull_sessions", "reviewed_frames"]

log = logging.getLogger(__name__)


def pull_sessions(
    client: Client,
    session_ids: Sequence[str],
    out_dir: str | os.PathLike,
    difficulty: str = "all",
) -> list[Path]:
    """Streams every session's labeled dataset into ``out_dir/<session id>/``, with the
    labels of KITTI level ``difficulty`` (easy, moderate, hard, all). Each manifest lists the
    frames a person reviewed (see :func:`reviewed_frames`); the log line counts them.

    Returns:
        The dataset folders, in the order of ``session_ids``.
    """
    folders = []
    for sid in session_ids:
        folder = Path(out_dir) / sid
        manifest = client.download_dataset(sid, folder, difficulty)
        log.info(
            "pulled session %s: %d frames (%d reviewed: complete labels), map revision %s",
            sid,
            len(manifest["frames"]),
            len(reviewed_frames(folder)),
            manifest["revision"],
        )
        folders.append(folder)
    return folders


def reviewed_frames(folder: str | os.PathLike) -> frozenset[str]:
    """The frame ids (file stems) of a pulled dataset's reviewed frames, whose labels a person
    completed: its ``manifest.json``'s ``reviewed_frames`` (frame indices).

    Empty for a folder without a manifest or a manifest without the list (a service from
    before reviews).

    Raises:
        ValueError: ``reviewed_frames`` is not a list of frame indices.
    """
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        return frozenset()
    manifest = json.loads(path.read_text(encoding="utf-8"))
    indices = manifest.get("reviewed_frames", []) if isinstance(manifest, dict) else None
    if not isinstance(indices, list) or not all(
        isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in indices
    ):
        raise ValueError(f"{path}: reviewed_frames: expected a list of frame indices")
    # The service names frame i's files by i, zero-padded to six digits (service.exports).
    return frozenset(f"{i:06d}" for i in indices)


def label_sources(
    labels: Sequence[str | os.PathLike], weight: float, labels_complete: bool = False
) -> list[Source]:
    """The label folders as training sources, ``weight`` each.

    With ``labels_complete`` every frame's labels are complete; else only those of a folder's
    reviewed frames (:func:`reviewed_frames`), and a folder without any gives no background
    loss at all.
    """
    sources = []
    for folder in labels:
        complete: bool | frozenset[str] = True
        if not labels_complete:
            complete = reviewed_frames(folder) or False
        sources.append(Source(folder, weight, complete))
    return sources


def _finetune_train() -> TrainConfig:
    config = get_config("tiny")
    config.optim = dataclasses.replace(config.optim, epochs=4, lr=3e-4)
    return config


@dataclass
class FinetuneConfig:
    """How a run is fine-tuned on labels mixed with its original labeled set."""

    # The training settings (optimiser, epochs, seed, threads, augmentation); the network and
    # its anchors come from the initial run.
    train: TrainConfig = field(default_factory=_finetune_train)
    epoch_size: int | None = None  # images sampled per epoch (None: all, once)
    source_weight: float = 1.0  # sampling weight of each original labeled folder
    label_weight: float = 1.0  # sampling weight of all label folders together


def finetune(
    init: str | os.PathLike,
    sources: Sequence[str | os.PathLike],
    labels: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    config: FinetuneConfig | None = None,
    labels_complete: bool = False,
    progress: bool = True,
) -> Run:
    """Fine-tunes ``init`` on ``sources`` + ``labels``.

    Resumes if ``out`` has a checkpoint of the same data; a checkpoint of other data (for
    example labels pulled again at a later map revision) is a ValueError: pick a new ``out``.

    Args:
        init: run directory or checkpoint to start from (its network and anchors are kept).
        sources: the original labeled KITTI object-layout folders.
        labels: pulled (or otherwise produced) label folders.
        out: run directory.
        config: the fine-tuning settings (default: :class:`FinetuneConfig`).
        labels_complete: the label folders label every car (ground truth). False (the
            default: labels pulled from the service are high-precision, low-recall) — their
            images give no background loss, so missed cars are not taught as background,
            except a folder's reviewed frames (its manifest's ``reviewed_frames``), which a
            person completed.
        progress: progress bars where stderr is a terminal.

    Returns:
        The run.
    """
    config = config or FinetuneConfig()
    if not labels:
        raise ValueError("labels: expected at least one label folder")
    mix = [Source(s, config.source_weight) for s in sources]
    mix += label_sources(labels, config.label_weight / len(labels), labels_complete)
    return fit(
        config.train,
        mix,
        out,
        init=init,
        resume=(Path(out) / CHECKPOINT_NAME).is_file(),
        epoch_size=config.epoch_size,
        progress=progress,
    )
