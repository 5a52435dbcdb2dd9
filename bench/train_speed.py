"""Training throughput of a preset on synthetic tensors (no data loading), NCHW vs NHWC.

    .venv/bin/python bench/train_speed.py [--config tiny] [--batch 16] [--threads 2]

Prints images/s of forward + backward + Adam step and the implied GFLOP/s (3 × the forward
FLOPs; the machine's fp32 matmul peak is about 385 GFLOP/s on the 2-core dev box).
"""

from __future__ import annotations

import argparse
import time

import torch

from trainer.config import get_config
from trainer.flops import forward_flops
from trainer.model import build_model


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="tiny")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=6)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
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
        print(
            f"{args.config} {layout} batch {args.batch} threads {args.threads}: "
            f"{rate:.1f} img/s, {3 * flops * rate / 1e9:.1f} GFLOP/s "
            f"({flops / 1e9:.2f} GFLOP/image forward)"
        )


if __name__ == "__main__":
    main()
