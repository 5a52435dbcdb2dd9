"""Inference speed: onnxruntime (fp32, optionally INT8) vs torch eager, at 1 and 2 threads.

    .venv/bin/python bench/onnx_inference.py                       # tiny + paper, untrained
    .venv/bin/python bench/onnx_inference.py --configs tiny --model service/assets/model.onnx
    .venv/bin/python bench/onnx_inference.py --configs tiny --int8 runs/tiny/model_int8.onnx

Prints one line per (config, engine, threads): images/s at batch 1 and the GFLOP/s implied
(forward FLOPs from torch's FLOP counter). Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from trainer.config import get_config
from trainer.export import export_untrained
from trainer.flops import forward_flops
from trainer.model import build_model


def _rate(fn, x, seconds: float, min_iters: int = 3) -> float:
    fn(x)  # warm-up
    fn(x)
    n, start = 0, time.perf_counter()
    while n < min_iters or time.perf_counter() - start < seconds:
        fn(x)
        n += 1
    return n * len(x) / (time.perf_counter() - start)


def _ort_session(path: Path, threads: int) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", default="tiny,paper")
    p.add_argument("--model", help="use this ONNX file for the tiny config (e.g. a trained one)")
    p.add_argument("--int8", help="also time this INT8 ONNX file (tiny)")
    p.add_argument("--seconds", type=float, default=3.0, help="timing per measurement")
    p.add_argument("--threads", default="1,2")
    args = p.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    print(f"{'config':<6} {'engine':<12} {'threads':>7} {'img/s':>8} {'GFLOP/s':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.configs.split(","):
            config = get_config(name)
            h, w = config.model.input_height, config.model.input_width
            torch.manual_seed(0)
            model = build_model(config.model).eval()
            flops = forward_flops(model, h, w)
            path = (
                Path(args.model) if (args.model and name == "tiny") else Path(tmp, f"{name}.onnx")
            )
            if not path.is_file():
                export_untrained(name, path)
            x = np.random.default_rng(0).uniform(size=(1, 3, h, w)).astype(np.float32)
            engines = [("onnx-fp32", path)]
            if args.int8 and name == "tiny":
                engines.append(("onnx-int8", Path(args.int8)))
            for t in threads:
                torch.set_num_threads(t)
                for channels_last in (False, True):
                    net = model.to(memory_format=torch.channels_last) if channels_last else model
                    xt = torch.from_numpy(x)
                    if channels_last:
                        xt = xt.contiguous(memory_format=torch.channels_last)
                    with torch.inference_mode():
                        rate = _rate(net, xt, args.seconds)
                    label = "torch-NHWC" if channels_last else "torch-NCHW"
                    print(f"{name:<6} {label:<12} {t:>7} {rate:>8.2f} {rate * flops / 1e9:>8.1f}")
                for label, onnx_path in engines:
                    session = _ort_session(onnx_path, t)
                    run = lambda a, s=session: s.run(None, {"image": a})  # noqa: E731
                    rate = _rate(run, x, args.seconds)
                    print(f"{name:<6} {label:<12} {t:>7} {rate:>8.2f} {rate * flops / 1e9:>8.1f}")
            print(f"{name}: {flops / 1e9:.2f} GFLOP per image forward, input {w}×{h}")


if __name__ == "__main__":
    main()
