"""Batched rigid transforms: SE(3) matrices, applying them, and weighted Kabsch.

``T_target_source`` maps source points into the target frame, ``p_t = R @ p_s + t``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ropnet_core.errors import InputError
from ropnet_core.shape_checks import check_shapes, work_dtype

__all__ = [
    'se3_compose',
    'se3_from_rt',
    'se3_inverse',
    'transform_normals',
    'transform_points',
    'weighted_kabsch',
]


def se3_from_rt(R: Tensor, t: Tensor) -> Tensor:
    """Homogeneous transforms from rotations and translations.

    Args:
        R: (B, 3, 3) rotations.
        t: (B, 3) translations.

    Returns:
        (B, 4, 4) transforms ``[[R, t], [0, 1]]``.
    """
    check_shapes(('R', R, 'B 3 3'), ('t', t, 'B 3'))
    T = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def se3_compose(T1: Tensor, T2: Tensor) -> Tensor:
    """Composition ``T1 @ T2`` (apply ``T2`` first), e.g. ``T_a_c = T_a_b @ T_b_c``.

    Args:
        T1: (B, 4, 4) transforms.
        T2: (B, 4, 4) transforms.

    Returns:
        (B, 4, 4) transforms.
    """
    check_shapes(('T1', T1, 'B 4 4'), ('T2', T2, 'B 4 4'))
    return T1 @ T2


def se3_inverse(T: Tensor) -> Tensor:
    """Inverse of rigid transforms, ``[[R^T, -R^T t], [0, 1]]``.

    Args:
        T: (B, 4, 4) rigid transforms.

    Returns:
        (B, 4, 4) inverse transforms.
    """
    check_shapes(('T', T, 'B 4 4'))
    R_inv = T[..., :3, :3].transpose(-1, -2)
    t_inv = -(R_inv @ T[..., :3, 3:]).squeeze(-1)
    return se3_from_rt(R_inv, t_inv)


def transform_points(transform: Tensor | tuple[Tensor, Tensor], points: Tensor) -> Tensor:
    """Apply rigid transforms to point sets: ``p' = R p + t``.

    Args:
        transform: (B, 4, 4) transforms, or a pair ``(R (B, 3, 3), t (B, 3))``.
        points: (B, N, 3) points.

    Returns:
        (B, N, 3) transformed points, in the dtype of ``points``.
    """
    if isinstance(transform, tuple):
        if len(transform) != 2:
            raise InputError(f'transform must be T or (R, t), got a tuple of {len(transform)}')
        R, t = transform
        check_shapes(('R', R, 'B 3 3'), ('t', t, 'B 3'), ('points', points, 'B N 3'))
    else:
        check_shapes(('T', transform, 'B 4 4'), ('points', points, 'B N 3'))
        R, t = transform[..., :3, :3], transform[..., :3, 3]
    R, t = R.to(points.dtype), t.to(points.dtype)
    return points @ R.transpose(-1, -2) + t[..., None, :]


def transform_normals(R: Tensor, normals: Tensor) -> Tensor:
    """Rotate normals (translations do not apply to directions).

    Args:
        R: (B, 3, 3) rotations.
        normals: (B, N, 3) normals.

    Returns:
        (B, N, 3) rotated normals, in the dtype of ``normals``.
    """
    check_shapes(('R', R, 'B 3 3'), ('normals', normals, 'B N 3'))
    return normals @ R.to(normals.dtype).transpose(-1, -2)


class _SpecialProcrustes(torch.autograd.Function):
    """Rotation ``R = V diag(1, 1, d) U^T`` from a cross-covariance ``H = U S V^T``.

    Autograd through ``torch.linalg.svd`` divides by ``s_i^2 - s_j^2`` and gives inf/NaN when
    singular values coincide (symmetric shapes, H near a multiple of I), although R itself is
    smooth there. The backward here uses the closed form of the rotation's derivative, whose
    denominators are ``s'_i + s'_j`` with ``s' = (s1, s2, d s3)``: finite unless H is
    (nearly) rank-deficient or the reflection fix is itself ill-posed (d = -1 and s2 = s3).
    """

    @staticmethod
    def forward(ctx: torch.autograd.function.FunctionCtx, H: Tensor) -> Tensor:
        U, S, Vh = torch.linalg.svd(H)
        V = Vh.transpose(-1, -2)
        det = torch.linalg.det(U) * torch.linalg.det(V)
        D = torch.ones_like(S)
        D[..., 2] = torch.where(det < 0, -1.0, 1.0)
        ctx.save_for_backward(U, S, V, D)
        return (V * D[..., None, :]) @ U.transpose(-1, -2)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: torch.autograd.function.FunctionCtx, grad_R: Tensor) -> Tensor:
        U, S, V, D = ctx.saved_tensors
        # With Q = R^T = U D V^T: dQ = U D W V^T, W_ij = (D G - G^T D)_ij / (s'_i + s'_j),
        # G = U^T dH V; the adjoint gives dL/dH = U D ((M - M^T) / (s'_i + s'_j)) V^T,
        # M = D U^T (dL/dQ) V.
        eps = torch.finfo(S.dtype).eps
        s_signed = S * D
        floor = eps * S[..., :1, None].clamp_min(eps)
        denom = (s_signed[..., :, None] + s_signed[..., None, :]).clamp_min(floor)
        M = D[..., :, None] * (U.transpose(-1, -2) @ grad_R.to(U.dtype).transpose(-1, -2) @ V)
        W = (M - M.transpose(-1, -2)) / denom
        return (U * D[..., None, :]) @ W @ V.transpose(-1, -2)


def weighted_kabsch(
    src: Tensor, tgt: Tensor, weights: Tensor | None = None, eps: float = 1e-8
) -> tuple[Tensor, Tensor]:
    """Rigid transform minimising ``sum_i w_i ||R src_i + t - tgt_i||^2`` (weighted Kabsch).

    Reflections are excluded (``det R = +1``). Differentiable in ``src``, ``tgt`` and
    ``weights``, with gradients that stay finite for symmetric point sets. The SVD runs in at
    least float32; results come back in the input dtype.

    Args:
        src: (B, N, 3) source points.
        tgt: (B, N, 3) corresponding target points.
        weights: (B, N) non-negative correspondence weights; None means uniform.
        eps: Lower bound of the weight sum, so that all-zero weights give a finite result.

    Returns:
        ``(R (B, 3, 3), t (B, 3))``, the transform ``T_target_source``.
    """
    check_shapes(('src', src, 'B N 3'), ('tgt', tgt, 'B N 3'))
    if weights is not None:
        check_shapes(('src', src, 'B N 3'), ('weights', weights, 'B N'))
    out_dtype = src.dtype if src.is_floating_point() else torch.float32
    work = work_dtype(src.dtype)
    # Autocast would run the covariance matmul in bf16; the SVD needs full precision.
    with torch.autocast(src.device.type, enabled=False):
        src_w, tgt_w = src.to(work), tgt.to(work)
        if weights is None:
            w = torch.ones(src.shape[:-1], dtype=work, device=src.device)
        else:
            w = weights.to(work)
        w = (w / w.sum(dim=-1, keepdim=True).clamp_min(eps))[..., None]
        centroid_src = (w * src_w).sum(dim=-2)
        centroid_tgt = (w * tgt_w).sum(dim=-2)
        H = (src_w - centroid_src[..., None, :]).transpose(-1, -2) @ (
            w * (tgt_w - centroid_tgt[..., None, :])
        )
        R = _SpecialProcrustes.apply(H)
        t = centroid_tgt - (R @ centroid_src[..., None]).squeeze(-1)
    return R.to(out_dtype), t.to(out_dtype)
