"""Fine-tuning on labels pulled from the labeling service, mixed with the original labeled set.

One code path for ``selfsup3d finetune`` and the self-training experiment: pull each session's
KITTI object-layout dataset over HTTP, then train from an initial run on the mix.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

from service.client import Client

__all__ = ["finetune", "pull_sessions"]

log = logging.getLogger(__name__)


def pull_sessions(
    client: Client, session_ids: Sequence[str], out_dir: str | os.PathLike
) -> list[Path]:
    """Streams every session's labeled dataset into ``out_dir/<session id>/``.

    Returns:
        The dataset folders, in the order of ``session_ids``.
    """
    folders = []
    for sid in session_ids:
        folder = Path(out_dir) / sid
        manifest = client.download_dataset(sid, folder)
        log.info(
            "pulled session %s: %d frames, map revision %s",
            sid,
            len(manifest["frames"]),
            manifest["revision"],
        )
        folders.append(folder)
    return folders


def finetune(
    init: str | os.PathLike,
    sources: Sequence[str | os.PathLike],
    labels: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    epochs: int,
    lr: float | None = None,
    epoch_size: int | None = None,
    source_weight: float = 1.0,
    label_weight: float = 1.0,
    seed: int | None = None,
    threads: int | None = None,
    labels_complete: bool = False,
) -> Path:
    """Fine-tunes ``init`` on ``sources`` + ``labels``.

    Resumes if ``out`` has a checkpoint of the same data; a checkpoint of other data (for
    example labels pulled again at a later map revision) is a ValueError: pick a new ``out``.

    Args:
        init: run directory or checkpoint to start from (its network and anchors are kept).
        sources: the original labeled KITTI object-layout folders.
        labels: pulled (or otherwise produced) label folders.
        out: run directory.
        epochs: fine-tuning epochs.
        lr: learning rate (default: the preset's).
        epoch_size: images sampled per epoch (default: all, once).
        source_weight: sampling weight of each source folder.
        label_weight: sampling weight of all label folders together.
        seed: seed (default: the preset's).
        threads: torch threads.
        labels_complete: the label folders label every car (ground truth). False (the
            default: labels pulled from the service are high-precision, low-recall) — their
            images give no background loss, so missed cars are not taught as background.

    Returns:
        The run directory.
    """
    from trainer.cli import build_parser, train

    if not labels:
        raise ValueError("labels: expected at least one label folder")
    weights = [source_weight] * len(sources) + [label_weight / len(labels)] * len(labels)
    argv = ["--data", ",".join(str(p) for p in [*sources, *labels])]
    argv += ["--weights", ",".join(f"{w:g}" for w in weights)]
    flags = ["1"] * len(sources) + ["1" if labels_complete else "0"] * len(labels)
    argv += ["--complete", ",".join(flags)]
    argv += ["--init", str(init), "--out", str(out), "--epochs", str(epochs)]
    for flag, value in (
        ("--lr", lr),
        ("--epoch-size", epoch_size),
        ("--seed", seed),
        ("--threads", threads),
    ):
        if value is not None:
            argv += [flag, str(value)]
    if (Path(out) / "checkpoint.pt").is_file():
        argv.append("--resume")
    return train(build_parser().parse_args(argv))
