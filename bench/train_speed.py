"""Training throughput against this machine's fp32 GEMM peak, measured in the same run.

    .venv/bin/python bench/train_speed.py [--config tiny] [--batch 16] [--threads 2]
    .venv/bin/python bench/train_speed.py --real DATA [--epochs 2] [--workers 1 2]

First the GEMM peak: best of several square fp32 ``torch.matmul`` (2048² and 4096²) with
``--threads`` threads, GFLOP/s = 2n³/t. Then, by default, forward + backward + Adam step on
synthetic tensors (no data loading), NCHW and NHWC interleaved (the machine may be shared).
With ``--real DATA`` (a KITTI object folder, e.g. from ``selfsup3d synth dataset --width 640
--height 192``) instead: the training DataLoader alone (images/s, first epoch decoding PNGs,
second from the image cache), then a real ``selfsup3d train --config CONFIG`` run per
``--workers`` value, its ``metrics.jsonl`` rates. Training GFLOP/s = 3 × forward FLOPs × images/s
(``trainer.flops.forward_flops``); every rate is also given as a fraction of the peak.

Measured 2026-12-17 on the 2-core box (shared, load ≈ 1.7; tiny, 0.90 GFLOP/image forward;
320 source frames at 640×192 from ``selfsup3d synth dataset``): peak 142–173 GFLOP/s; compute
only 28–32 img/s = 47–54 % of peak (NCHW ≈ NHWC); ``selfsup3d train`` 1 worker 18.7 img/s = 31 %
(epoch 0, PNG decode) and 26.9 img/s = 44 % (epoch 1, cached); 2 workers no faster (17.2, 20.0),
same losses; the loader alone 63 img/s (PNG decode) and 305 img/s (cached), 1 worker.

Measured 2026-12-24 on a slower 2-core box (peak 46–69 GFLOP/s, drifting within the hour), the
same data, ``--epochs 3 --workers 0 1`` then ``--workers 1 0``: 1 worker 52 / 69 / 69 % of peak
in epochs 0 / 1 / 2, and 49 / 72 / 88 % in the second run; 0 workers 47 / 61 / 65 % and
53 / 60 / 59 %; the loader alone, 1 worker, 39–48 img/s (PNG decode), 200–222 img/s (cached).

Measured 2026-12-24 on a 2-core AMD EPYC with AVX-512 (peak 216–236 GFLOP/s), the same data and
runs: 1 worker 64 / 90 / 96 % and 68 / 107 / 106 %; 0 workers 90 / 99 / 100 % and
88 / 117 / 109 %; the loader alone, 1 worker, 155–157 img/s (PNG decode), 855–926 img/s
(cached). Above 100 %: the 3 × forward convention overcounts the backward pass (the first
layer needs no input gradient), and oneDNN's convolutions outrun ``torch.matmul`` there.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from trainer.config import get_config
from trainer.flops import forward_flops
from trainer.model import build_model


def gemm_peak(threads: int, sizes: tuple[int, ...] = (2048, 4096), repeats: int = 4) -> float:
    """Best fp32 matmul GFLOP/s over ``sizes`` (square, ``repeats`` tries each)."""
    torch.set_num_threads(threads)
    best = 0.0
    for n in sizes:
        a, b = torch.rand(n, n), torch.rand(n, n)
        torch.matmul(a, b)  # warm up
        for _ in range(repeats):
            start = time.perf_counter()
            torch.matmul(a, b)
            best = max(best, 2 * n**3 / (time.perf_counter() - start) / 1e9)
    return best


def _rate_line(label: str, rate: float, flops: float, peak: float) -> str:
    gflops = 3 * flops * rate / 1e9
    return f"{label}: {rate:.1f} img/s, {gflops:.1f} GFLOP/s = {100 * gflops / peak:.0f} % of peak"


def compute_only(args: argparse.Namespace, peak: float) -> None:
    """Forward + backward + Adam on random tensors, NCHW vs NHWC interleaved."""
    config = get_config(args.config)
    h, w = config.model.input_height, config.model.input_width
    for channels_last in (False, True, False, True):  # interleaved: the machine may be shared
        torch.manual_seed(0)
        model = build_model(config.model)
        flops = forward_flops(model, h, w)
        x = torch.rand(args.batch, 3, h, w)
        if channels_last:
            model = model.to(memory_format=torch.channels_last)
            x = x.contiguous(memory_format=torch.channels_last)
        opt = torch.optim.Adam(model.parameters(), 1e-3)
        for step in range(args.steps + 2):
            if step == 2:
                start = time.perf_counter()
            loss = model(x).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        rate = args.batch * args.steps / (time.perf_counter() - start)
        layout = "NHWC" if channels_last else "NCHW"
        label = f"compute only, {args.config} {layout} batch {args.batch} threads {args.threads}"
        print(_rate_line(label, rate, flops, peak) + f" ({flops / 1e9:.2f} GFLOP/image fwd)")


def loader_only(args: argparse.Namespace, workers: int) -> None:
    """The training DataLoader of ``fit`` without the model: images/s per epoch."""
    from trainer.data import MixedDataset, MixedSampler
    from trainer.fit import _data_and_model, _loader

    config = get_config(args.config)
    config.data.num_workers = workers
    torch.manual_seed(config.seed)
    config, datasets, _ = _data_and_model(config, [args.real], [True], None, None)
    sampler = MixedSampler([len(d) for d in datasets], [1.0], None, config.seed)
    loader = _loader(MixedDataset(datasets), sampler, config, config.optim.batch_size)
    for epoch in range(2):
        sampler.set_epoch(epoch)
        start, n = time.perf_counter(), 0
        for batch in loader:
            n += len(batch["image"])
        rate = n / (time.perf_counter() - start)
        what = "PNG decode + letterbox + augment" if epoch == 0 else "cached images + augment"
        print(f"loader only, {workers} worker(s), epoch {epoch} ({what}): {rate:.1f} img/s")


def real_run(args: argparse.Namespace, workers: int) -> None:
    """One ``selfsup3d train`` run, its metrics.jsonl rates against the peak measured just
    before it (the machine may be shared: the peak moves with the load)."""
    peak = gemm_peak(args.threads)
    print(f"GEMM peak before the run: {peak:.1f} GFLOP/s, load {os.getloadavg()[0]:.2f}")
    exe = Path(sys.executable).with_name("selfsup3d")
    with tempfile.TemporaryDirectory() as out:
        cmd = [str(exe), "train", "--data", args.real, "--config", args.config, "--out", out]
        cmd += ["--epochs", str(args.epochs), "--workers", str(workers), "--no-progress"]
        cmd += ["--threads", str(args.threads)]
        subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)
        records = [json.loads(line) for line in Path(out, "metrics.jsonl").read_text().splitlines()]
    for r in records:
        gflops = r["train_gflop_per_s"]
        print(
            f"selfsup3d train, {workers} worker(s), epoch {r['epoch']}: "
            f"{r['images_per_s']:.1f} img/s, {gflops:.1f} GFLOP/s = {100 * gflops / peak:.0f} % "
            f"of peak (loss {r['loss']:.4f})"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="tiny")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--real", help="KITTI object folder: loader alone + real training runs")
    p.add_argument("--epochs", type=int, default=2, help="--real: epochs per training run")
    p.add_argument("--workers", type=int, nargs="+", default=[1], help="--real: loader workers")
    args = p.parse_args()
    peak = gemm_peak(args.threads)
    print(
        f"GEMM peak (fp32 matmul, {args.threads} threads): {peak:.1f} GFLOP/s; "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}"
    )
    if args.real is None:
        compute_only(args, peak)
    else:
        for workers in args.workers:
            loader_only(args, workers)
        for workers in args.workers:
            real_run(args, workers)
    print(
        f"GEMM peak again: {gemm_peak(args.threads):.1f} GFLOP/s, "
        f"load average {os.getloadavg()[0]:.2f}"
    )


if __name__ == "__main__":
    main()
