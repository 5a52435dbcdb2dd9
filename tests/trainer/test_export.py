"""trainer.export: ONNX checker, metadata contract, torch-vs-onnxruntime parity, dynamic batch."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from mapping.contracts.decoding import decode, preprocess
from mapping.contracts.model_spec import ModelSpec
from trainer.config import TrainConfig
from trainer.export import export, export_untrained, read_metadata
from trainer.model import build_model

from .conftest import small_config


def _session(path) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def test_export_parity_and_metadata(tmp_path):
    config = small_config()
    torch.manual_seed(0)
    model = build_model(config.model)
    # Non-trivial BatchNorm statistics, so folding them into the convs is exercised.
    model.train()
    with torch.no_grad():
        for _ in range(3):
            model(torch.rand(4, 3, 96, 256))
    model.eval()
    path = tmp_path / "m.onnx"
    spec = export(model, config, path, data_manifest_sha256="abc123")
    onnx.checker.check_model(onnx.load(str(path)))
    meta = read_metadata(path)
    assert ModelSpec.from_metadata(meta) == spec
    assert meta["data_manifest_sha256"] == "abc123"
    assert TrainConfig.from_dict(json.loads(meta["config"])).to_json() == config.to_json()
    session = _session(path)
    assert dict(session.get_modelmeta().custom_metadata_map) == meta
    (inp,), (out,) = session.get_inputs(), session.get_outputs()
    assert (inp.name, out.name) == ("image", "raw")
    assert inp.type == "tensor(float)" and out.type == "tensor(float)"
    rng = np.random.default_rng(0)
    for batch in (1, 3):  # dynamic batch
        x = rng.uniform(size=(batch, 3, 96, 256)).astype(np.float32)
        got = session.run(None, {"image": x})[0]
        with torch.inference_mode():
            want = model(torch.from_numpy(x)).numpy()
        assert got.shape == (batch, *spec.output_shape)
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_export_untrained_is_decodable(tmp_path, kitti_camera):
    path = tmp_path / "tiny.onnx"
    spec = export_untrained("tiny", path)
    assert (spec.input_width, spec.input_height) == (640, 192)
    session = _session(path)
    spec_back = ModelSpec.from_metadata(dict(session.get_modelmeta().custom_metadata_map))
    assert spec_back == spec
    image = np.random.default_rng(0).integers(0, 255, (375, 1242, 3), dtype=np.uint8)
    x, box = preprocess(image, spec)
    raw = session.run(None, {spec.input_name: x})[0]
    dets = decode(raw[0], spec, kitti_camera, box, score_threshold=0.0, nms_iou=0.5)
    assert 0 < len(dets) <= 100 and all(d.is_finite() for d in dets)
    # Same seed, same bytes of weights.
    export_untrained("tiny", tmp_path / "again.onnx")
    a, b = onnx.load(str(path)), onnx.load(str(tmp_path / "again.onnx"))
    assert [t.raw_data for t in a.graph.initializer] == [t.raw_data for t in b.graph.initializer]
    with pytest.raises(ValueError, match="unknown ModelConfig field"):
        export_untrained("tiny", tmp_path / "x.onnx", no_such_field=1)


def test_paper_config_builds_runs_and_exports(tmp_path):
    """Darknet-19 + passthrough at a reduced input (same layers; the full size is in bench/)."""
    path = tmp_path / "paper.onnx"
    spec = export_untrained("paper", path, input_width=256, input_height=128)
    assert spec.num_anchors == 12 and spec.stride == 32
    session = _session(path)
    x = np.random.default_rng(0).uniform(size=(1, 3, 128, 256)).astype(np.float32)
    assert session.run(None, {"image": x})[0].shape == (1, 4, 8, 12, spec.num_channels)


def test_int8_quantisation_keeps_contract(tmp_path):
    from trainer.export import quantize_int8

    src, dst = tmp_path / "fp32.onnx", tmp_path / "int8.onnx"
    spec = export_untrained("tiny", src, input_width=256, input_height=96)
    rng = np.random.default_rng(0)
    calib = (rng.uniform(size=(1, 3, 96, 256)).astype(np.float32) for _ in range(4))
    quantize_int8(src, dst, calib)
    meta = read_metadata(dst)
    assert meta["quantization"] == "int8-qdq" and ModelSpec.from_metadata(meta) == spec
    x = rng.uniform(size=(2, 3, 96, 256)).astype(np.float32)
    got = _session(dst).run(None, {"image": x})[0]
    want = _session(src).run(None, {"image": x})[0]
    assert got.shape == want.shape
    # Quantisation error is small against the output's range (untrained, calibrated on noise).
    assert np.abs(got - want).max() < 0.05 * np.abs(want).max()
    assert any(n.op_type == "QuantizeLinear" for n in onnx.load(str(dst)).graph.node)
