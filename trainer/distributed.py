"""Data-parallel training over several processes (``torchrun``, gloo on CPU).

``torchrun --nproc_per_node 2 -m selfsup3d.cli train ...`` starts two processes; each sees
``WORLD_SIZE``/``RANK``/``LOCAL_RANK`` and the rendezvous address in its environment. Each
process takes every ``world``-th item of the same deterministic epoch (so the union of the
shards is exactly the single-process epoch), trains on ``batch_size / world`` images per step,
and DistributedDataParallel averages the gradients — one step of the group is one step of the
single-process run on the whole batch (up to batch-norm statistics, which stay per process).
Only rank 0 writes checkpoints, logs and progress.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import torch
import torch.distributed as dist
from torch.utils.data import Sampler

__all__ = ["DistInfo", "ShardedSampler", "init_distributed", "shutdown"]


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in the group (rank 0 of 1 when not distributed)."""

    rank: int = 0
    world: int = 1

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Joins the process group torchrun set up (gloo); a no-op outside torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="gloo")
    return DistInfo(rank=dist.get_rank(), world=dist.get_world_size())


def shutdown(info: DistInfo) -> None:
    """Leaves the group once every rank is done: a rank that tears gloo down while another
    still writes its checkpoint can abort ("terminate called without an active exception")."""
    if info.enabled and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def broadcast_object(info: DistInfo, value):
    """Rank 0's ``value`` on every rank (e.g. anchors computed once)."""
    if not info.enabled:
        return value
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def mean_over_ranks(info: DistInfo, values: dict[str, float]) -> dict[str, float]:
    """Averages per-process scalars (epoch losses) over the group."""
    if not info.enabled or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return {k: float(v) / info.world for k, v in zip(keys, t.tolist(), strict=True)}


class EpochSampler(Protocol):
    """A sampler with a length that reshuffles per epoch (``trainer.data.MixedSampler``)."""

    def set_epoch(self, epoch: int) -> None: ...
    def __len__(self) -> int: ...
    def __iter__(self) -> Iterator[int]: ...


class ShardedSampler(Sampler):
    """Every ``world``-th item of an inner sampler's epoch, starting at ``rank``.

    All ranks get the same number of items (the epoch is cut to a multiple of ``world``), so
    every process runs the same number of steps and the gradient all-reduce never waits on a
    process that has finished.
    """

    def __init__(self, inner: EpochSampler, info: DistInfo):
        self.inner, self.info = inner, info

    def set_epoch(self, epoch: int) -> None:
        self.inner.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.inner) // self.info.world

    def __iter__(self):
        items = list(self.inner)
        usable = len(items) - len(items) % self.info.world
        return iter(items[self.info.rank : usable : self.info.world])
