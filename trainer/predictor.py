"""A model on disk (run directory, checkpoint or exported ONNX) as a predict function."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mapping.contracts.model_spec import ModelSpec

__all__ = ["load_predictor"]


def load_predictor(
    model: str | os.PathLike, threads: int = 2
) -> tuple[Callable[[np.ndarray], np.ndarray], ModelSpec, str]:
    """(predict function, spec, description) for a run dir, checkpoint or ONNX file.

    ``predict`` maps (B, 3, H, W) float32 images to the raw output (see
    :mod:`mapping.contracts.decoding`).

    Raises:
        FileNotFoundError: no such model.
        ValueError: the file is no selfsup3d model (not ONNX, no decoder metadata, not a
            checkpoint); the message names it.
    """
    path = Path(model)
    if path.suffix == ".onnx":
        return _onnx_predictor(path, threads)
    import torch

    from trainer.checkpoint import load_model
    from trainer.engine import torch_predictor

    torch.set_num_threads(threads)
    net, config, _ = load_model(path)
    if config.channels_last:
        net = net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # Module.to takes it; the stubs omit it
    return torch_predictor(net, config.channels_last), net.spec, f"torch:{path}"


def _onnx_predictor(path: Path, threads: int):
    import onnxruntime as ort

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such model")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.log_severity_level = 3  # errors only: a bad file is reported below, once
    try:
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime's own exception types (InvalidProtobuf, Fail, …)
        reason = str(exc).split(":")[-1].strip() or type(exc).__name__
        raise ValueError(f"{path}: not a loadable ONNX model ({reason})") from None
    try:
        spec = ModelSpec.from_metadata(dict(session.get_modelmeta().custom_metadata_map))
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(
            f"{path}: an ONNX model without selfsup3d decoder metadata ({exc})"
        ) from None

    def predict(images: np.ndarray) -> np.ndarray:
        return session.run([spec.output_name], {spec.input_name: images})[0]

    return predict, spec, f"onnx:{path}"
