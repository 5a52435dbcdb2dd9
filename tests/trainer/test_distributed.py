"""Data-parallel training: the sampler's shards, and a real two-process torchrun."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from trainer.checkpoint import load_checkpoint
from trainer.data import MixedSampler
from trainer.distributed import DistInfo, ShardedSampler


def test_shards_partition_the_epoch():
    inner = MixedSampler([10, 7], [1.0, 2.0], 21, seed=3)
    inner.set_epoch(2)
    full = list(inner)
    shards = [ShardedSampler(inner, DistInfo(rank=r, world=2)) for r in range(2)]
    for s in shards:
        s.set_epoch(2)
    a, b = (list(s) for s in shards)
    assert len(a) == len(b) == len(shards[0]) == len(full) // 2
    assert sorted(a + b) == sorted(full[: 2 * len(a)])
    assert a == full[0 : 2 * len(a) : 2]  # rank r takes every world-th item from r


def test_torchrun_two_processes_train_one_model(fixture_dataset, tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    cmd += ["-m", "selfsup3d.cli", "train", "--data", str(fixture_dataset), "--out", str(out)]
    cmd += ["--epochs", "2", "--epoch-size", "16", "--batch-size", "8", "--workers", "0"]
    cmd += ["--threads", "2", "--no-progress", "--seed", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "2 processes" in done.stderr
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [0, 1]  # one log: only rank 0 writes
    assert all(r["images"] == 16 for r in lines)  # both shards counted
    assert all(np.isfinite(r["loss"]) for r in lines)
    state = load_checkpoint(out)
    assert state["epoch"] == 1
    assert not any(k.startswith("module.") for k in state["model"])  # the bare network
