"""Checkpoints: the resolved config, weights and training state in one ``.pt`` file.

A run directory (``selfsup3d train --out RUN``) holds ``checkpoint.pt`` (the latest epoch),
``config.json`` (the resolved configuration) and ``metrics.jsonl`` (one line per epoch).
Functions that take a model accept either the run directory or a checkpoint file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from trainer.config import TrainConfig
from trainer.model import Detector, build_model

__all__ = [
    "CHECKPOINT_NAME",
    "load_checkpoint",
    "load_model",
    "resolve_checkpoint",
    "save_checkpoint",
]

CHECKPOINT_NAME = "checkpoint.pt"
FORMAT = "selfsup3d-checkpoint-1"


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A run directory or a checkpoint file → the checkpoint file (FileNotFoundError if none)."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint (expected a run directory or a .pt file)")
    return path


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> None:
    """Writes atomically (a crash never leaves a half-written checkpoint)."""
    path = Path(path)
    tmp = path.with_suffix(".tmp")
    torch.save({"format": FORMAT, **state}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint dict, with ``config`` turned back into a :class:`TrainConfig`."""
    file = resolve_checkpoint(path)
    try:
        state = torch.load(file, map_location="cpu", weights_only=False)
    except Exception as exc:  # whatever unpickling a foreign file raises (UnpicklingError, EOF…)
        reason = " ".join(str(exc).split())[:120] or type(exc).__name__
        raise ValueError(f"{file}: not a selfsup3d checkpoint ({reason})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"{file}: not a selfsup3d checkpoint")
    state["config"] = TrainConfig.from_dict(state["config"])
    return state


def load_model(path: str | os.PathLike) -> tuple[Detector, TrainConfig, dict[str, Any]]:
    """(model in eval mode, its config, the checkpoint dict) from a run dir or checkpoint."""
    state = load_checkpoint(path)
    config = state["config"]
    model = build_model(config.model, config.loss)
    model.load_state_dict(state["model"])
    model.eval()
    return model, config, state
