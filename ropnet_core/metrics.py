"""Registration and overlap metrics of the paper (Sec. 4): Error(R), Error(t), MAE(R), MAE(t).

``Error(R)``/``Error(t)`` are RPMNet's isotropic errors, ``MAE(R)``/``MAE(t)`` DCP's anisotropic
ones; the overlap precision/recall is that of the paper's Table 4.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ropnet_core.errors import InputError
from ropnet_core.geometry import check_shapes, rotmat_to_euler

__all__ = [
    'RegistrationErrors',
    'overlap_precision_recall',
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
