"""Registration and overlap metrics of the paper (Sec. 4): Error(R), Error(t), MAE(R), MAE(t).

``Error(R)``/``Error(t)`` are RPMNet's isotropic errors, ``MAE(R)``/``MAE(t)`` DCP's anisotropic
ones; the overlap precision/recall is that of the paper's Table 4. The ROC AUC of the continuous
overlap scores (:func:`overlap_roc_auc`) says how well the scores rank overlapping points above
the others, whatever the top-N1 cut.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.stats import rankdata
from torch import Tensor

from ropnet_core.errors import InputError
from ropnet_core.geometry import check_shapes, rotmat_to_euler

__all__ = [
    'OverlapAUC',
    'RegistrationErrors',
    'overlap_precision_recall',
    'overlap_roc_auc',
    'registration_errors',
    'rotation_error_about_axis',
    'summarise',
]


@dataclass(frozen=True)
class RegistrationErrors:
    """Per-pair registration errors; every field is a (B,) float64 tensor, detached."""

    error_r_deg: Tensor
    """Isotropic rotation error: angle of ``R_gt^T R_pred`` (degrees)."""
    error_t: Tensor
    """Isotropic translation error ``||R_gt^T (t_pred - t_gt)||_2`` (unit of the points)."""
    mae_r_deg: Tensor
    """Mean absolute difference of the extrinsic xyz Euler angles (degrees)."""
    mae_t: Tensor
    """Mean absolute difference of the translation components (unit of the points)."""


def registration_errors(T_pred: Tensor, T_gt: Tensor) -> RegistrationErrors:
    """Errors of predicted transforms against the ground truth, computed in float64.

    float32 rotations are not exactly orthonormal, which puts a floor of about 0.02 deg under
    ``error_r_deg`` (the arccos is ill-conditioned near 0); pass float64 for exact checks.

    Args:
        T_pred: (B, 4, 4) predicted ``T_target_source``.
        T_gt: (B, 4, 4) ground-truth ``T_target_source``.

    Returns:
        The (B,) errors of each pair.
    """
    check_shapes(('T_pred', T_pred, 'B 4 4'), ('T_gt', T_gt, 'B 4 4'))
    T_pred = T_pred.detach().to(torch.float64)
    T_gt = T_gt.detach().to(torch.float64)
    R_pred, t_pred = T_pred[:, :3, :3], T_pred[:, :3, 3]
    R_gt, t_gt = T_gt[:, :3, :3], T_gt[:, :3, 3]

    R_residual = R_gt.transpose(-1, -2) @ R_pred
    trace = R_residual.diagonal(dim1=-2, dim2=-1).sum(dim=-1)
    error_r_deg = torch.rad2deg(torch.arccos(((trace - 1) / 2).clamp(-1.0, 1.0)))
    t_residual = (R_gt.transpose(-1, -2) @ (t_pred - t_gt)[..., None]).squeeze(-1)
    error_t = torch.linalg.vector_norm(t_residual, dim=-1)

    # Wrapped to [-180, 180] so that e.g. 179 vs -179 deg counts as 2 deg.
    euler_diff = rotmat_to_euler(R_pred, 'xyz') - rotmat_to_euler(R_gt, 'xyz')
    euler_diff = torch.remainder(euler_diff + 180.0, 360.0) - 180.0
    mae_r_deg = euler_diff.abs().mean(dim=-1)
    mae_t = (t_pred - t_gt).abs().mean(dim=-1)
    return RegistrationErrors(error_r_deg, error_t, mae_r_deg, mae_t)


def rotation_error_about_axis(T_pred: Tensor, T_gt: Tensor, axis: Tensor | None = None) -> Tensor:
    """Error(R) of a shape symmetric about ``axis``: the angle left after the best turn about it.

    A surface of revolution looks the same after any turn about its axis, so the clouds cannot
    show that part of the rotation. This is ``min_theta angle((S(theta) R_gt)^T R_pred)`` with
    S(theta) a turn about ``axis`` in the target frame, in closed form: with Q = R_pred R_gt^T
    and a the unit axis, ``trace(S^T Q) = a^T Q a + cos(theta) (tr Q - a^T Q a) + sin(theta)
    a . vee(Q - Q^T)``, whose maximum over theta is ``a^T Q a + sqrt(A^2 + B^2)`` for those two
    coefficients A and B. At most :func:`registration_errors`'s ``error_r_deg``.

    Args:
        T_pred: (B, 4, 4) predicted ``T_target_source`` (only the rotation is read).
        T_gt: (B, 4, 4) ground truth.
        axis: (3,) symmetry axis in the target frame (need not be unit length); default +y,
            the axis of revolution of the procedural families.

    Returns:
        (B,) float64 angles in degrees.
    """
    check_shapes(('T_pred', T_pred, 'B 4 4'), ('T_gt', T_gt, 'B 4 4'))
    axis = torch.tensor([0.0, 1.0, 0.0]) if axis is None else axis
    axis = axis.detach().to(torch.float64).reshape(-1)
    norm = float(torch.linalg.vector_norm(axis)) if axis.numel() == 3 else 0.0
    if not norm > 0.0 or not np.isfinite(norm):
        raise InputError(f'axis must be a finite non-zero 3-vector, got {axis.tolist()}')
    a = axis / norm
    Q = T_pred.detach().to(torch.float64)[:, :3, :3] @ T_gt.detach().to(torch.float64)[
        :, :3, :3
    ].transpose(-1, -2)
    along = torch.einsum('i,bij,j->b', a, Q, a)
    A = Q.diagonal(dim1=-2, dim2=-1).sum(dim=-1) - along
    skew = Q - Q.transpose(-1, -2)
    B = (a * torch.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], dim=-1)).sum(dim=-1)
    best_trace = along + torch.sqrt(A**2 + B**2)
    return torch.rad2deg(torch.arccos(((best_trace - 1) / 2).clamp(-1.0, 1.0)))


def summarise(errors: RegistrationErrors | list[RegistrationErrors]) -> dict[str, float]:
    """Aggregate errors over pairs (and over batches when given a list).

    Recall at ``x`` deg is the fraction of pairs with ``error_r_deg < x``.

    Args:
        errors: One batch of errors or a list of batches.

    Returns:
        ``error_r_mean``, ``error_r_median``, ``error_t_mean``, ``error_t_median``,
        ``mae_r_mean``, ``mae_t_mean``, ``recall_1deg``, ``recall_5deg`` and ``count`` (the
        number of pairs).

    Raises:
        InputError: ``errors`` holds no pairs.
    """
    batches = [errors] if isinstance(errors, RegistrationErrors) else list(errors)
    if not all(isinstance(batch, RegistrationErrors) for batch in batches):
        raise InputError('errors must be a RegistrationErrors or a list of them')
    if not batches:
        raise InputError('cannot summarise zero registration pairs')

    def column(name: str) -> np.ndarray:
        return np.concatenate(
            [
                getattr(batch, name).detach().cpu().to(torch.float64).reshape(-1).numpy()
                for batch in batches
            ]
        )

    error_r, error_t = column('error_r_deg'), column('error_t')
    if error_r.size == 0:
        raise InputError('cannot summarise zero registration pairs')
    return {
        'error_r_mean': float(error_r.mean()),
        'error_r_median': float(np.median(error_r)),
        'error_t_mean': float(error_t.mean()),
        'error_t_median': float(np.median(error_t)),
        'mae_r_mean': float(column('mae_r_deg').mean()),
        'mae_t_mean': float(column('mae_t').mean()),
        'recall_1deg': float((error_r < 1.0).mean()),
        'recall_5deg': float((error_r < 5.0).mean()),
        'count': int(error_r.size),
    }


def overlap_precision_recall(pred_mask: Tensor, gt_mask: Tensor) -> tuple[float, float]:
    """Precision and recall of predicted overlapping points, micro-averaged over the batch.

    Conventions for empty sets: with nothing predicted the precision is 1.0 (no false
    positives); with nothing to find the recall is 1.0 (nothing missed).

    Args:
        pred_mask: (B, N) bool, points predicted to lie in the overlap.
        gt_mask: (B, N) bool, points that do.

    Returns:
        ``(precision, recall)`` in [0, 1].
    """
    check_shapes(('pred_mask', pred_mask, 'B N'), ('gt_mask', gt_mask, 'B N'))
    if pred_mask.dtype != torch.bool or gt_mask.dtype != torch.bool:
        raise InputError(
            f'pred_mask and gt_mask must be bool, got {pred_mask.dtype} and {gt_mask.dtype}'
        )
    true_pos = int((pred_mask & gt_mask).sum())
    predicted = int(pred_mask.sum())
    actual = int(gt_mask.sum())
    precision = true_pos / predicted if predicted else 1.0
    recall = true_pos / actual if actual else 1.0
    return precision, recall


@dataclass(frozen=True)
class OverlapAUC:
    """ROC AUC of overlap scores against the true overlap (0.5: chance, 1: perfect ranking)."""

    pooled: float
    """AUC of all points of all pairs together (NaN when they hold one class only)."""
    pair_mean: float
    """Mean of the per-pair AUCs over the pairs holding both classes (NaN when none does)."""
    pairs_scored: int
    """Pairs that hold both overlapping and non-overlapping points (those in ``pair_mean``)."""


def _roc_auc(scores: np.ndarray, truth: np.ndarray) -> float:
    """Mann-Whitney AUC of 1-D scores, ties counted half; NaN with one class only."""
    positives = int(truth.sum())
    negatives = truth.size - positives
    if positives == 0 or negatives == 0:
        return float('nan')
    ranks = rankdata(scores, method='average')  # tied scores share their mean rank
    rank_sum = float(ranks[truth].sum())
    return (rank_sum - positives * (positives + 1) / 2.0) / (positives * negatives)


def overlap_roc_auc(
    scores: np.ndarray | Tensor | Sequence[np.ndarray],
    truth: np.ndarray | Tensor | Sequence[np.ndarray],
) -> OverlapAUC:
    """ROC AUC of continuous per-point overlap scores against boolean overlap labels.

    The AUC is the probability that a random overlapping point scores above a random
    non-overlapping one, ties counting one half (the Mann-Whitney statistic). Points whose
    score is not finite are left out: that is how padded points of pairs with fewer points
    (:meth:`ropnet_core.inference.Predictions.concatenate`) are marked.

    Args:
        scores: (P, N) scores (any real values; higher means more likely in the overlap), or P
            arrays of per-pair lengths.
        truth: (P, N) bool labels, or P arrays matching ``scores``.

    Returns:
        The pooled AUC, the mean of the per-pair AUCs and how many pairs it averages.

    Raises:
        InputError: shapes that differ, labels that are not bool, or no pairs.
    """
    if isinstance(scores, Tensor):
        scores = scores.detach().cpu().double().numpy()
    if isinstance(truth, Tensor):
        truth = truth.detach().cpu().numpy()
    score_rows = [np.asarray(row, dtype=np.float64).reshape(-1) for row in scores]
    truth_rows = [np.asarray(row) for row in truth]
    if not score_rows:
        raise InputError('overlap_roc_auc needs at least one pair')
    if len(score_rows) != len(truth_rows):
        raise InputError(f'{len(score_rows)} score rows for {len(truth_rows)} label rows')
    kept_scores, kept_truth, per_pair = [], [], []
    for i, (row, labels) in enumerate(zip(score_rows, truth_rows, strict=True)):
        if labels.dtype != np.bool_:
            raise InputError(f'overlap labels must be bool, got {labels.dtype}')
        labels = labels.reshape(-1)
        if labels.shape != row.shape:
            raise InputError(f'pair {i}: {row.shape[0]} scores for {labels.shape[0]} labels')
        valid = np.isfinite(row)
        kept_scores.append(row[valid])
        kept_truth.append(labels[valid])
        per_pair.append(_roc_auc(row[valid], labels[valid]))
    scored = np.asarray([auc for auc in per_pair if not np.isnan(auc)])
    return OverlapAUC(
        pooled=_roc_auc(np.concatenate(kept_scores), np.concatenate(kept_truth)),
        pair_mean=float(scored.mean()) if scored.size else float('nan'),
        pairs_scored=int(scored.size),
    )
