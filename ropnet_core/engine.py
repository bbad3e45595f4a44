"""Steps shared by ``ropnet-train`` and ``ropnet-eval``: one optimisation step, batched prediction
with per-pair latency, and the paper's metrics over a set of predictions.

Batches are the dicts of :class:`ropnet_core.data.pairs.PairDataset` (or of a pairs file):
``src`` (B, N, 6), ``tgt`` (B, M, 6) and, where the ground truth is known, ``T_gt`` (B, 4, 4),
``overlap_src`` (B, N) bool and ``overlap_tgt`` (B, M) bool.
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

import numpy as np
import torch
from torch import nn

from ropnet_core import geometry
from ropnet_core.errors import InputError
from ropnet_core.losses import ROPNetLoss
from ropnet_core.metrics import overlap_precision_recall, registration_errors, summarise
from ropnet_core.model import ROPNet

__all__ = [
    'Predictions',
    'StepResult',
    'autocast',
    'batch_to_device',
    'iterate_in_batches',
    'predict',
    'prefetch',
    'resolve_device',
    'scale_pair_rotations',
    'summarise_predictions',
    'synchronize',
    'train_step',
]


def batch_to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, torch.Tensor]:
    """Move the tensors of a batch to ``device`` (floats as float32); other values are dropped.

    Args:
        batch: collated batch; numpy arrays are converted.
        device: target device.
    """
    moved: dict[str, torch.Tensor] = {}
    for name, value in batch.items():
        if isinstance(value, np.ndarray):
            value = torch.from_numpy(value)
        if not isinstance(value, torch.Tensor):
            continue
        if value.is_floating_point():
            value = value.float()
        moved[name] = value.to(device, non_blocking=True)
    return moved


def scale_pair_rotations(
    batch: Mapping[str, torch.Tensor], factor: float
) -> dict[str, torch.Tensor]:
    """The same pairs with every ground-truth rotation angle scaled by ``factor`` (a rotation
    curriculum): the target, the translation and the overlap labels are unchanged and the source
    is re-posed so that ``tgt ~ R' @ src' + t`` with ``R' = scale_rotation(R, factor)``.

    Args:
        batch: ``src`` (B, N, 6) xyz + normals, ``T_gt`` (B, 4, 4), and any other entries (kept).
        factor: angle scale in [0, 1].

    Returns:
        A new batch dict; the input is not modified.
    """
    if not 0.0 <= factor <= 1.0:
        raise InputError(f'rotation scale must be in [0, 1], got {factor}')
    out = dict(batch)
    if factor == 1.0:
        return out
    T_gt = batch['T_gt']
    rot = T_gt[:, :3, :3].double()
    scaled = geometry.scale_rotation(rot, factor)
    # src' = R'^T R src: the source points (and normals) seen from the smaller rotation.
    move = (scaled.transpose(1, 2) @ rot).to(batch['src'].dtype)
    src = batch['src']
    out['src'] = torch.cat(
        [src[..., :3] @ move.transpose(1, 2), src[..., 3:] @ move.transpose(1, 2)], dim=-1
    )
    T_new = T_gt.clone()
    T_new[:, :3, :3] = scaled.to(T_gt.dtype)
    out['T_gt'] = T_new
    return out


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager[Any]:
    """bf16 autocast on ``device`` (CPU or CUDA) when ``enabled``, else a no-op context."""
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=enabled)


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """Turn ``auto``/``cpu``/``cuda``/``cuda:N`` into a device; under torchrun ``cuda`` means
    ``cuda:LOCAL_RANK``.

    Raises:
        InputError: unknown name, or CUDA asked for but not available.
    """
    if name == 'auto':
        name = 'cuda' if torch.cuda.is_available() else 'cpu'
    if name == 'cpu':
        return torch.device('cpu')
    if name == 'cuda' or name.startswith('cuda:'):
        if not torch.cuda.is_available():
            raise InputError(
                f'device {name!r} asked for, but this torch build or machine has no CUDA device'
            )
        if name == 'cuda':
            return torch.device('cuda', local_rank)
        try:
            return torch.device(name)
        except RuntimeError as err:
            raise InputError(f'unknown device {name!r}: {err}') from err
    raise InputError(f'unknown device {name!r}; use auto, cpu, cuda or cuda:N')


def synchronize(device: torch.device) -> None:
    """Wait for queued kernels, so that wall-clock timings cover the work (CUDA only)."""
    if device.type == 'cuda':
        torch.cuda.synchronize(device)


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


@dataclass
class Predictions:
    """Predictions over a set of pairs, in input order.

    Attributes:
        T_pred: (P, 4, 4) float64 predicted ``T_target_source`` (maps source into target).
        time_s: (P,) float64 forward-pass wall time per pair (s): a batch's time divided by its
            size.
        T_gt: (P, 4, 4) float64 ground truth, or ``None`` when the pairs have none.
        overlap_gt: (P, N) bool ground-truth source overlap labels, or ``None``.
        overlap_cg: (P, N) bool the CG head's top-N1 source points by overlap score, or ``None``.
        overlap_tfmr: (P, N) bool the representative points kept by TFMR, or ``None``.
    """

    T_pred: np.ndarray
    time_s: np.ndarray
    T_gt: np.ndarray | None = None
    overlap_gt: np.ndarray | None = None
    overlap_cg: np.ndarray | None = None
    overlap_tfmr: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.T_pred.shape[0])

    @staticmethod
    def concatenate(parts: Iterable[Predictions]) -> Predictions:
        """Join predictions of consecutive (or per-rank) subsets, padding masks with False."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return Predictions(np.zeros((0, 4, 4)), np.zeros(0))

        def join(name: str) -> np.ndarray | None:
            arrays = [getattr(p, name) for p in parts]
            if any(a is None for a in arrays):
                return None
            if arrays[0].ndim == 2 and arrays[0].dtype == bool:
                width = max(a.shape[1] for a in arrays)
                arrays = [np.pad(a, ((0, 0), (0, width - a.shape[1]))) for a in arrays]
            return np.concatenate(arrays)

        return Predictions(
            T_pred=join('T_pred'),
            time_s=join('time_s'),
            T_gt=join('T_gt'),
            overlap_gt=join('overlap_gt'),
            overlap_cg=join('overlap_cg'),
            overlap_tfmr=join('overlap_tfmr'),
        )


def _index_mask(idx: torch.Tensor, num_points: int) -> torch.Tensor:
    """(B, K) indices -> (B, num_points) bool mask."""
    mask = torch.zeros(idx.shape[0], num_points, dtype=torch.bool, device=idx.device)
    return mask.scatter_(1, idx, True)


def predict(
    model: ROPNet,
    batches: Iterable[Mapping[str, Any]],
    device: torch.device,
    num_iters: int | None = None,
    bf16: bool = False,
) -> Predictions:
    """Run the network in eval mode over batches, timing each forward pass.

    Args:
        model: the (unwrapped) network; it is put in eval mode and left there.
        batches: dicts with ``src`` (B, N, 6), ``tgt`` (B, M, 6) and optionally ``T_gt`` and
            ``overlap_src``.
        device: where to run.
        num_iters: TFMR iterations (``None``: the model's test-time default, 2).
        bf16: bfloat16 autocast.

    Returns:
        :class:`Predictions` in the order of the batches.
    """
    model.eval()
    top_n1 = model.config.tfmr.top_n1
    parts: list[Predictions] = []
    with torch.inference_mode():
        for raw in batches:
            batch = batch_to_device(raw, device)
            synchronize(device)
            start = time.perf_counter()
            with autocast(device, bf16):
                output = model(
                    batch['src'], batch['tgt'], num_iters=num_iters, target_overlap=False
                )
            T_pred = output.T_target_source.float()
            synchronize(device)
            elapsed = time.perf_counter() - start
            size, num_points = batch['src'].shape[:2]
            part = Predictions(
                T_pred=T_pred.double().cpu().numpy(), time_s=np.full(size, elapsed / size)
            )
            if 'T_gt' in batch:
                part.T_gt = batch['T_gt'].double().cpu().numpy()
            if 'overlap_src' in batch:
                # The CG head's prediction is the top-N1 set the model keeps (Table 4, "CG").
                cg_idx = output.overlap_src.float().topk(min(top_n1, num_points), dim=1).indices
                part.overlap_gt = batch['overlap_src'].bool().cpu().numpy()
                part.overlap_cg = _index_mask(cg_idx, num_points).cpu().numpy()
                part.overlap_tfmr = (
                    _index_mask(output.representative_idx, num_points).cpu().numpy()
                )
            parts.append(part)
    return Predictions.concatenate(parts)


def summarise_predictions(predictions: Predictions) -> dict[str, float]:
    """The paper's metrics over a set of predictions.

    Returns:
        ``count``, ``time_s_mean``, ``time_s_median`` (per-pair latency) and, when the ground
        truth is known, the keys of :func:`ropnet_core.metrics.summarise` (``error_r_mean``,
        ``error_t_mean``, ``mae_r_mean``, ``mae_t_mean``, medians, ``recall_1deg``,
        ``recall_5deg``) and ``mae_r_median``, ``mae_t_median``; with overlap labels also
        ``overlap_precision_cg``, ``overlap_recall_cg``, ``overlap_precision_tfmr``,
        ``overlap_recall_tfmr`` (micro averages).

    Raises:
        InputError: no predictions.
    """
    if not len(predictions):
        raise InputError('cannot summarise zero predictions')
    summary: dict[str, float] = {
        'count': len(predictions),
        'time_s_mean': float(np.mean(predictions.time_s)),
        'time_s_median': float(np.median(predictions.time_s)),
    }
    if predictions.T_gt is not None:
        errors = registration_errors(
            torch.from_numpy(predictions.T_pred), torch.from_numpy(predictions.T_gt)
        )
        summary.update(summarise(errors))
        summary['mae_r_median'] = float(errors.mae_r_deg.median())
        summary['mae_t_median'] = float(errors.mae_t.median())
    if predictions.overlap_gt is not None:
        gt = torch.from_numpy(predictions.overlap_gt)
        for name in ('cg', 'tfmr'):
            pred = torch.from_numpy(getattr(predictions, f'overlap_{name}'))
            precision, recall = overlap_precision_recall(pred, gt)
            summary[f'overlap_precision_{name}'] = precision
            summary[f'overlap_recall_{name}'] = recall
    return summary


def iterate_in_batches(
    arrays: Mapping[str, np.ndarray], batch_size: int
) -> Iterator[dict[str, np.ndarray]]:
    """Slice equally long arrays into consecutive batches (the last may be smaller).

    Args:
        arrays: name -> (P, ...) array.
        batch_size: pairs per batch, at least 1.
    """
    if batch_size < 1:
        raise InputError(f'batch size must be at least 1, got {batch_size}')
    count = len(next(iter(arrays.values())))
    for start in range(0, count, batch_size):
        yield {name: value[start : start + batch_size] for name, value in arrays.items()}
