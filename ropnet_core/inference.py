"""Inference shared by ``ropnet-train`` (validation) and ``ropnet-eval``: batched prediction with
per-pair latency, and the paper's metrics over a set of predictions.

Batches are the dicts of :class:`ropnet_core.data.pairs.PairDataset` (or of a pairs file):
``src`` (B, N, 6), ``tgt`` (B, M, 6) and, where the ground truth is known, ``T_gt`` (B, 4, 4),
``overlap_src`` (B, N) bool and ``overlap_tgt`` (B, M) bool.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ropnet_core.device import autocast, batch_to_device, synchronize
from ropnet_core.errors import InputError
from ropnet_core.metrics import (
    overlap_precision_recall,
    overlap_roc_auc,
    registration_errors,
    summarise,
)
from ropnet_core.model import ROPNet

__all__ = ['Predictions', 'iterate_in_batches', 'predict', 'summarise_predictions']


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
        overlap_score: (P, N) float32 the CG head's continuous source overlap scores O_X in
            [0, 1] (the last iteration's), or ``None``; NaN marks padding.
    """

    T_pred: np.ndarray
    time_s: np.ndarray
    T_gt: np.ndarray | None = None
    overlap_gt: np.ndarray | None = None
    overlap_cg: np.ndarray | None = None
    overlap_tfmr: np.ndarray | None = None
    overlap_score: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.T_pred.shape[0])

    @staticmethod
    def concatenate(parts: Iterable[Predictions]) -> Predictions:
        """Join predictions of consecutive (or per-rank) subsets, padding masks with False and
        scores with NaN where the subsets' clouds differ in size."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return Predictions(np.zeros((0, 4, 4)), np.zeros(0))

        def join(name: str) -> np.ndarray | None:
            arrays = [getattr(p, name) for p in parts]
            if any(a is None for a in arrays):
                return None
            if arrays[0].ndim == 2 and name.startswith('overlap_'):
                width = max(a.shape[1] for a in arrays)
                fill = False if arrays[0].dtype == bool else np.nan
                arrays = [
                    np.pad(a, ((0, 0), (0, width - a.shape[1])), constant_values=fill)
                    for a in arrays
                ]
            return np.concatenate(arrays)

        return Predictions(
            T_pred=join('T_pred'),
            time_s=join('time_s'),
            T_gt=join('T_gt'),
            overlap_gt=join('overlap_gt'),
            overlap_cg=join('overlap_cg'),
            overlap_tfmr=join('overlap_tfmr'),
            overlap_score=join('overlap_score'),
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
                T_pred=T_pred.double().cpu().numpy(),
                time_s=np.full(size, elapsed / size),
                overlap_score=output.overlap_src.float().cpu().numpy(),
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
        ``overlap_recall_tfmr`` (micro averages) and, with the scores, ``overlap_auc`` (ROC AUC
        of the scores, all points pooled) and ``overlap_auc_pair_mean`` (mean per-pair AUC), see
        :func:`ropnet_core.metrics.overlap_roc_auc`.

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
    if predictions.overlap_gt is not None and predictions.overlap_score is not None:
        auc = overlap_roc_auc(predictions.overlap_score, predictions.overlap_gt)
        summary['overlap_auc'] = auc.pooled
        summary['overlap_auc_pair_mean'] = auc.pair_mean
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
