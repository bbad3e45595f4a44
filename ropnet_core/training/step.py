"""One optimisation step and the background prefetch of the batches it trains on.

Batches are the dicts of :class:`ropnet_core.data.pairs.PairDataset`: ``src`` (B, N, 6),
``tgt`` (B, M, 6), ``T_gt`` (B, 4, 4), ``overlap_src`` (B, N) bool and ``overlap_tgt`` (B, M)
bool, already on the step's device.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from ropnet_core.device import autocast
from ropnet_core.errors import InputError
from ropnet_core.losses import ROPNetLoss

__all__ = ['StepResult', 'prefetch', 'train_step']


@dataclass(frozen=True)
class StepResult:
    """Outcome of one optimisation step.

    Attributes:
        losses: ``total``, ``fin``, ``init``, ``ol``, ``sim`` of the batch (before the update).
        grad_norm: global L2 norm of the gradients before clipping.
        skipped: the gradients were not finite, so the parameters were left unchanged.
        times_s: wall seconds of ``forward`` (forward pass and loss), ``backward`` and
            ``update`` (gradient norm, clipping and the optimiser step). On a GPU these are
            launch times, not kernel times: the work is asynchronous until the losses are read.
    """

    losses: dict[str, float]
    grad_norm: float
    skipped: bool
    times_s: dict[str, float] = field(default_factory=dict)


_END = object()


def prefetch(items: Iterable[Any], transform: Any = None, depth: int = 2) -> Iterator[Any]:
    """Yield ``transform(item)`` for the items in order, made ahead by a background thread.

    The thread runs at the lowest scheduling priority where the OS allows it (Linux), so on a
    small CPU it fills the gaps of the training step's threads instead of preempting them. It
    should run numpy work (pair generation) only: torch operators in a second thread start a
    second OpenMP team, which on 2 cores slowed the training step by a third (measured with the
    neighbour search moved there). An exception in the thread is raised here, at the item where
    it happened; leaving the loop early stops the thread.

    Args:
        items: what to iterate, e.g. a DataLoader.
        transform: callable applied to each item in the thread (None: identity).
        depth: items made ahead at most (>= 1).
    """
    if depth < 1:
        raise InputError(f'depth must be at least 1, got {depth}')
    ready: queue.Queue[Any] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(value: Any) -> bool:
        while not stop.is_set():
            try:
                ready.put(value, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        with contextlib.suppress(OSError, AttributeError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        try:
            for item in items:
                if not put(item if transform is None else transform(item)):
                    return
        except BaseException as err:  # noqa: BLE001 - re-raised in the consumer
            put((_END, err))
            return
        put((_END, None))

    thread = threading.Thread(target=produce, name='ropnet-prefetch', daemon=True)
    thread.start()
    try:
        while True:
            value = ready.get()
            if isinstance(value, tuple) and len(value) == 2 and value[0] is _END:
                if value[1] is not None:
                    raise value[1]
                return
            yield value
    finally:
        stop.set()
        thread.join()


def train_step(
    model: nn.Module,
    loss_fn: ROPNetLoss,
    optimizer: torch.optim.Optimizer,
    batch: Mapping[str, torch.Tensor],
    device: torch.device,
    bf16: bool = False,
    grad_clip: float = 0.0,
    num_iters: int | None = None,
) -> StepResult:
    """Forward, loss, backward and update on one batch (already on ``device``).

    A step whose gradients are not finite is skipped rather than applied. Under
    DistributedDataParallel the gradients are already averaged over ranks when they are
    checked, so every rank takes the same decision.

    Args:
        model: ROPNet (possibly wrapped by DistributedDataParallel), in training mode.
        loss_fn: the loss module.
        optimizer: optimiser over ``model``'s parameters.
        batch: ``src``, ``tgt``, ``T_gt``, ``overlap_src``, ``overlap_tgt``.
        device: the device of the batch (selects the autocast kind).
        bf16: run forward and loss under bfloat16 autocast.
        grad_clip: clip the global gradient norm to this value (0: no clipping).
        num_iters: TFMR iterations of the forward pass (None: the model's training value; 0:
            the CG module alone).
    """
    start = time.perf_counter()
    optimizer.zero_grad(set_to_none=True)
    with autocast(device, bf16):
        output = model(batch['src'], batch['tgt'], num_iters=num_iters)
        terms = loss_fn(output, batch)
    forward_done = time.perf_counter()
    terms.total.backward()
    backward_done = time.perf_counter()
    params = [p for p in model.parameters() if p.grad is not None]
    max_norm = grad_clip if grad_clip > 0 else math.inf
    grad_norm = float(torch.nn.utils.clip_grad_norm_(params, max_norm)) if params else 0.0
    skipped = not math.isfinite(grad_norm)
    if skipped:
        optimizer.zero_grad(set_to_none=True)
    else:
        optimizer.step()
    times = {
        'forward': forward_done - start,
        'backward': backward_done - forward_done,
        'update': time.perf_counter() - backward_done,
    }
    return StepResult(
        losses=terms.as_floats(), grad_norm=grad_norm, skipped=skipped, times_s=times
    )
