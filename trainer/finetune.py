"""Fine-tuning on labels pulled from the labeling service, mixed with the original labeled set.

One code path for ``selfsup3d finetune`` and the self-training experiment: pull each session's
KITTI object-layout dataset over HTTP, then train (:func:`trainer.fit.fit`) from an initial run
on the mix.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from service.client import Client
from trainer.checkpoint import CHECKPOINT_NAME
from trainer.config import TrainConfig, get_config
from trainer.fit import Run, Source, fit

__all__ = ["FinetuneConfig", "finetune", "pull_sessions"]

log = logging.getLogger(__name__)


def pull_sessions(
    client: Client,
    session_ids: Sequence[str],
    out_dir: str | os.PathLike,
    difficulty: str = "all",
) -> list[Path]:
    """Streams every session's labeled dataset into ``out_dir/<session id>/``, with the
    labels of KITTI level ``difficulty`` (easy, moderate, hard, all).

    Returns:
        The dataset folders, in the order of ``session_ids``.
    """
    folders = []
    for sid in session_ids:
        folder = Path(out_dir) / sid
        manifest = client.download_dataset(sid, folder, difficulty)
        log.info(
            "pulled session %s: %d frames, map revision %s",
            sid,
            len(manifest["frames"]),
            manifest["revision"],
        )
        folders.append(folder)
    return folders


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
            images give no background loss, so missed cars are not taught as background.
        progress: progress bars where stderr is a terminal.

    Returns:
        The run.
    """
    config = config or FinetuneConfig()
    if not labels:
        raise ValueError("labels: expected at least one label folder")
    mix = [Source(s, config.source_weight) for s in sources]
    mix += [Source(p, config.label_weight / len(labels), labels_complete) for p in labels]
    return fit(
        config.train,
        mix,
        out,
        init=init,
        resume=(Path(out) / CHECKPOINT_NAME).is_file(),
        epoch_size=config.epoch_size,
        progress=progress,
    )
