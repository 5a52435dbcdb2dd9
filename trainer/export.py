"""ONNX export of the detector: one function, fixed names, dynamic batch, full metadata.

The exported graph has input ``image`` float32 (N, 3, H, W) RGB in [0, 1] and output ``raw``
float32 (N, H/stride, W/stride, K, C) — the layout of :mod:`mapping.contracts.decoding`. Its
``metadata_props`` hold :meth:`ModelSpec.as_metadata` plus ``config`` (the resolved
:class:`TrainConfig` JSON), ``config_sha256``, ``data_manifest_sha256`` (hash of the training data
manifest; empty for an untrained model) and ``producer_version``.

Read a model's spec back without torch: ``ModelSpec.from_metadata(dict(
onnxruntime.InferenceSession(path).get_modelmeta().custom_metadata_map))``.
"""

from __future__ import annotations

import copy
import hashlib
import os
import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import onnx
import torch

from mapping.contracts.model_spec import ModelSpec
from trainer.config import TrainConfig, get_config
from trainer.model import Detector, build_model

__all__ = ["export", "export_untrained", "quantize_int8", "read_metadata"]

OPSET = 17
PRODUCER_VERSION = "selfsup3d-trainer 1"


def export(
    model: Detector,
    config: TrainConfig,
    path: str | os.PathLike,
    data_manifest_sha256: str = "",
    extra_metadata: dict[str, str] | None = None,
) -> ModelSpec:
    """Exports a detector to ONNX and checks the file.

    Args:
        model: the trained network (any mode/device/memory format; it is not modified).
        config: its resolved configuration (with the anchors it was trained with).
        path: output ``.onnx`` file.
        data_manifest_sha256: hash identifying the training data.
        extra_metadata: more string key/value pairs to record.

    Returns:
        The model's :class:`ModelSpec` (what the decoder will read back).
    """
    spec = config.model.spec()
    if spec != model.spec:
        raise ValueError("config.model does not describe this model (spec differs)")
    net = copy.deepcopy(model).float().cpu().eval().to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]  # Module.to takes it; the stubs omit it
    dummy = torch.zeros(1, 3, spec.input_height, spec.input_width)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            net,
            (dummy,),
            str(path),
            input_names=[spec.input_name],
            output_names=[spec.output_name],
            dynamic_axes={spec.input_name: {0: "batch"}, spec.output_name: {0: "batch"}},
            opset_version=OPSET,
            do_constant_folding=True,
            dynamo=False,
        )
    proto = onnx.load(str(path))
    config_json = config.to_json()
    meta = spec.as_metadata()
    meta.update(
        {
            "config": config_json,
            "config_sha256": hashlib.sha256(config_json.encode()).hexdigest(),
            "data_manifest_sha256": data_manifest_sha256,
            "producer_version": PRODUCER_VERSION,
        }
    )
    meta.update(extra_metadata or {})
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, str(value)
    proto.doc_string = (
        "selfsup3d anchor-distance monocular 3D detector (see mapping.contracts.decoding)"
    )
    onnx.checker.check_model(proto, full_check=True)
    onnx.save(proto, str(path))
    return spec


def export_untrained(
    config_name: str, path: str | os.PathLike, seed: int = 0, **model_overrides
) -> ModelSpec:
    """Exports a randomly initialised model of a preset (for tests of the ONNX consumers).

    Args:
        config_name: ``"tiny"`` or ``"paper"``.
        path: output ``.onnx`` file.
        seed: initialisation seed (same seed, same weights).
        model_overrides: ModelConfig fields to change (e.g. ``input_width=320``).
    """
    config = get_config(config_name)
    for key, value in model_overrides.items():
        if not hasattr(config.model, key):
            raise ValueError(f"export_untrained: unknown ModelConfig field {key!r}")
        setattr(config.model, key, value)
    torch.manual_seed(seed)
    model = build_model(config.model)
    return export(model, config, path, data_manifest_sha256="", extra_metadata={"untrained": "1"})


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The ``metadata_props`` of an ONNX file."""
    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


def quantize_int8(
    src: str | os.PathLike, dst: str | os.PathLike, calibration: Iterable[np.ndarray]
) -> None:
    """Static INT8 quantisation (onnxruntime, QDQ format, per-channel weights).

    Args:
        src: float ONNX model from :func:`export`.
        dst: output model; keeps the metadata of ``src``, plus ``quantization: int8-qdq``.
        calibration: network inputs (1, 3, H, W) float32 (a few hundred training images).
    """
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    meta = read_metadata(src)
    name = meta.get("input_name", "image")

    class Reader(CalibrationDataReader):
        def __init__(self):
            self._it = iter(calibration)

        def get_next(self):
            batch = next(self._it, None)
            return None if batch is None else {name: np.asarray(batch, dtype=np.float32)}

    dst = Path(dst)
    pre = dst.with_suffix(".pre.onnx")
    quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
    try:
        quantize_static(
            str(pre),
            str(dst),
            Reader(),
            quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
        )
    finally:
        pre.unlink(missing_ok=True)
    proto = onnx.load(str(dst))
    del proto.metadata_props[:]
    for key, value in {**meta, "quantization": "int8-qdq"}.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto)
    onnx.save(proto, str(dst))
