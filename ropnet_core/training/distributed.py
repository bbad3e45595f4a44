"""Data-parallel training under ``torchrun``: the process group and the collectives the loop
needs (gloo on a CPU, nccl on a GPU). Without torchrun every helper is a no-op for one rank."""

from __future__ import annotations

import gc
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
import torch.distributed as dist

__all__ = ['Distributed', 'init_distributed', 'run_in_group']

_T = TypeVar('_T')


@dataclass(frozen=True)
class Distributed:
    """This process's place in the job.

    Attributes:
        rank: global rank (0 writes the logs and checkpoints).
        local_rank: rank on this machine (selects the GPU).
        world_size: number of ranks.
        owns_group: this process created the process group (and destroys it).
    """

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    owns_group: bool = False

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        """Wait for every rank (no-op for one)."""
        if self.enabled:
            dist.barrier()

    def gather(self, value: Any) -> list[Any]:
        """Every rank's ``value`` (picklable), in rank order, on every rank."""
        if not self.enabled:
            return [value]
        parts: list[Any] = [None] * self.world_size
        dist.all_gather_object(parts, value)
        return parts

    def mean(self, values: dict[str, float], device: torch.device) -> dict[str, float]:
        """Averages of per-rank scalars over the ranks (e.g. the loss of the global batch)."""
        if not self.enabled:
            return values
        names = sorted(values)
        packed = torch.tensor([values[n] for n in names], dtype=torch.float64, device=device)
        dist.all_reduce(packed)
        return dict(zip(names, (packed / self.world_size).tolist()))

    def from_main(self, values: list[float], device: torch.device) -> list[float]:
        """Rank 0's ``values`` on every rank (so that all take the same decision)."""
        if not self.enabled:
            return values
        packed = torch.tensor(values, dtype=torch.float64, device=device)
        dist.broadcast(packed, src=0)
        return packed.tolist()


def init_distributed(device_name: str) -> Distributed:
    """Join the process group that torchrun describes in the environment (if any)."""
    world_size = int(os.environ.get('WORLD_SIZE', '1'))
    if world_size <= 1:
        return Distributed()
    rank = int(os.environ['RANK'])
    local_rank = int(os.environ.get('LOCAL_RANK', rank))
    if dist.is_initialized():
        return Distributed(rank, local_rank, world_size, owns_group=False)
    use_cuda = device_name.startswith('cuda') or (
        device_name == 'auto' and torch.cuda.is_available()
    )
    if use_cuda:
        torch.cuda.set_device(local_rank)
    dist.init_process_group('nccl' if use_cuda else 'gloo')
    return Distributed(rank, local_rank, world_size, owns_group=True)


def run_in_group(device_name: str, work: Callable[[Distributed], _T]) -> _T:
    """``work(distributed)`` inside the torchrun process group, which is destroyed after it
    when this process created it.

    ``work`` must drop its references to the ``DistributedDataParallel`` wrapper when it
    returns: one that outlives its process group is destroyed at interpreter exit, and gloo
    then aborts the process ("terminate called without an active exception"; 4-5 runs in 40 of
    a two-rank CPU job, none in 40 with the wrapper freed first).
    """
    distributed = init_distributed(device_name)
    try:
        return work(distributed)
    finally:
        if distributed.owns_group:
            gc.collect()
            dist.destroy_process_group()
