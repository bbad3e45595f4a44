"""The data loaders of the loop: a rank's shuffled share of an epoch, resumable mid-epoch, and
an ordered pass for validation, with workers that stay out of the training step's way."""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
from collections.abc import Iterator
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset, Sampler
from torch.utils.data.distributed import DistributedSampler

from ropnet_core.training.distributed import Distributed

__all__ = ['SkipSampler', 'background_worker', 'eval_loader', 'train_loader']


class SkipSampler(Sampler[int]):
    """The indices of a sampler after the first ``skip`` (resuming inside an epoch)."""

    def __init__(self, base: Sampler[int], skip: int) -> None:
        self.base = base
        self.skip = skip

    def __iter__(self) -> Iterator[int]:
        return itertools.islice(iter(self.base), self.skip, None)

    def __len__(self) -> int:
        return max(0, len(self.base) - self.skip)  # type: ignore[arg-type]


def background_worker(worker_id: int) -> None:
    """DataLoader worker set-up: one thread at the lowest priority, deaf to Ctrl-C.

    The workers share the machine with the training step's OpenMP threads; on a small CPU a
    worker at equal priority preempts one of them and the whole team waits for it (measured on
    2 cores: 675 ms per step with one such worker, 544 ms with none). A terminal's Ctrl-C
    reaches the whole process group; a worker that quit on it would break the clean stop of the
    main process (:class:`~ropnet_core.training.signals.SignalStop`), which ends the workers.
    """
    del worker_id
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    with contextlib.suppress(OSError, AttributeError):
        os.nice(19)


def train_loader(
    dataset: Dataset[Any],
    distributed: Distributed,
    *,
    seed: int,
    epoch: int,
    skip_batches: int,
    batch_size: int,
    workers: int,
    pin_memory: bool,
) -> DataLoader[Any]:
    """The rest of an epoch of ``dataset``: this rank's shuffled share, past the first
    ``skip_batches`` batches (those a resumed run already trained on).

    Args:
        dataset: the epoch's data set.
        distributed: this process's rank in the job.
        seed: the run's seed (``train.seed``): the shuffle and the workers' seeds follow it.
        epoch: the epoch (re-shuffles).
        skip_batches: batches of the epoch already done.
        batch_size: pairs per batch and rank.
        workers: worker processes (0: load in this process).
        pin_memory: pin the batches (for a CUDA device).
    """
    base = DistributedSampler(
        dataset,
        num_replicas=distributed.world_size,
        rank=distributed.rank,
        shuffle=True,
        seed=seed,
    )
    base.set_epoch(epoch)
    # A generator of our own keeps the worker seeds off the global RNG, so a resumed run draws
    # exactly what an uninterrupted one does.
    generator = torch.Generator().manual_seed(seed * 100003 + epoch)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=SkipSampler(base, skip_batches * batch_size),
        num_workers=workers,
        pin_memory=pin_memory,
        generator=generator,
        worker_init_fn=background_worker,
    )


def eval_loader(
    dataset: Dataset[Any], *, seed: int, batch_size: int, workers: int
) -> DataLoader[Any]:
    """``dataset`` in order, in batches of ``batch_size`` (workers seeded from ``seed``)."""
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=False,
        num_workers=workers,
        generator=torch.Generator().manual_seed(seed),
        worker_init_fn=background_worker,
    )
