"""Batched torch geometry: rotations, rigid transforms, Kabsch, sampling, neighbours, features.

Every function takes tensors with a leading batch dimension ``B`` and works on any device and
floating dtype (results are created with ``x.device``/``x.dtype``). Transforms follow the package
convention: ``T_target_source`` maps source points into the target frame, ``p_t = R @ p_s + t``.
Quaternions are ``(x, y, z, w)`` like scipy; Euler angles are in degrees and follow scipy's
sequence names (lower case extrinsic, upper case intrinsic).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from ropnet_core.errors import InputError

__all__ = [
    'ball_query',
    'ball_query_from_knn',
    'chamfer_distance',
    'check_shapes',
    'estimate_normals',
    'euler_to_rotmat',
    'farthest_point_sample',
    'gather_points',
    'knn',
    'point_pair_features',
    'quat_to_rotmat',
    'rotmat_to_euler',
    'rotmat_to_quat',
    'scale_rotation',
    'se3_compose',
    'se3_from_rt',
    'se3_inverse',
    'transform_normals',
    'transform_points',
    'weighted_kabsch',
]

_AXES = 'xyz'


def check_shapes(*specs: tuple[str, object, str]) -> dict[str, int]:
    """Check that tensors have the expected rank and sizes, consistently across arguments.

    Args:
        *specs: ``(name, value, spec)`` triples; ``spec`` names each dimension, space separated:
            digits are fixed sizes, other names must agree wherever they recur
            (e.g. ``('src', src, 'B N 3'), ('tgt', tgt, 'B N 3')``).

    Returns:
        The size bound to each symbolic dimension name.

    Raises:
        InputError: A value is not a tensor or does not match its spec.
    """
    sizes: dict[str, int] = {}
    for name, value, spec in specs:
        dims = spec.split()
        if not isinstance(value, Tensor):
            raise InputError(f'{name} must be a torch.Tensor, got {type(value).__name__}')
        if value.ndim != len(dims):
            raise InputError(
                f'{name} must have shape ({", ".join(dims)}), got {tuple(value.shape)}'
            )
        for dim, size in zip(dims, value.shape, strict=True):
            expected = int(dim) if dim.isdigit() else sizes.setdefault(dim, size)
            if size != expected:
                raise InputError(
                    f'{name} must have shape ({", ".join(dims)}) with {dim}={expected}, '
                    f'got {tuple(value.shape)}'
                )
    return sizes


def _work_dtype(dtype: torch.dtype) -> torch.dtype:
    """Dtype for numerically sensitive steps: at least float32 (bf16/f16/int are promoted)."""
    return torch.promote_types(dtype, torch.float32)


# --------------------------------------------------------------------------------------------
# Rotations


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrices from quaternions.

    Args:
        q: (B, 4) quaternions ``(x, y, z, w)``; normalised here, need not be unit.

    Returns:
        (B, 3, 3) rotation matrices.
    """
    check_shapes(('q', q, 'B 4'))
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z),
        2 * (x * y - z * w),
        2 * (x * z + y * w),
        2 * (x * y + z * w),
        1 - 2 * (x * x + z * z),
        2 * (y * z - x * w),
        2 * (x * z - y * w),
        2 * (y * z + x * w),
        1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Quaternions from rotation matrices (Shepperd's method, stable for every angle).

    Args:
        R: (B, 3, 3) rotation matrices.

    Returns:
        (B, 4) unit quaternions ``(x, y, z, w)`` with ``w >= 0``.
    """
    check_shapes(('R', R, 'B 3 3'))
    m = R.reshape(*R.shape[:-2], 9).unbind(-1)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    # 4 * q_c^2 for each component c in (x, y, z, w); the largest gives the best-conditioned row.
    diag = torch.stack(
        [
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
            1 + m00 + m11 + m22,
        ],
        dim=-1,
    )
    # Row c holds 4 * q_c * (x, y, z, w).
    candidates = torch.stack(
        [
            torch.stack([diag[..., 0], m01 + m10, m02 + m20, m21 - m12], dim=-1),
            torch.stack([m01 + m10, diag[..., 1], m12 + m21, m02 - m20], dim=-1),
            torch.stack([m02 + m20, m12 + m21, diag[..., 2], m10 - m01], dim=-1),
            torch.stack([m21 - m12, m02 - m20, m10 - m01, diag[..., 3]], dim=-1),
        ],
        dim=-2,
    )
    best = diag.argmax(dim=-1)[..., None, None].expand(*diag.shape[:-1], 1, 4)
    q = candidates.gather(-2, best).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(q[..., 3:] < 0, -q, q)


def scale_rotation(R: Tensor, factor: Tensor | float) -> Tensor:
    """The rotations about the same axes by ``factor`` times the angle (geodesic interpolation
    from the identity: ``exp(factor * log(R))``).

    Args:
        R: (B, 3, 3) rotation matrices.
        factor: scalar or (B,) angle scale.

    Returns:
        (B, 3, 3) rotation matrices.
    """
    check_shapes(('R', R, 'B 3 3'))
    q = rotmat_to_quat(R)  # w >= 0: the angle is at most pi
    half = torch.atan2(torch.linalg.vector_norm(q[:, :3], dim=-1), q[:, 3])
    axis = q[:, :3] / torch.sin(half).clamp_min(1e-12)[:, None]
    scaled = torch.as_tensor(factor, dtype=R.dtype, device=R.device) * half
    return quat_to_rotmat(
        torch.cat([axis * torch.sin(scaled)[:, None], torch.cos(scaled)[:, None]], dim=-1)
    )


def _parse_seq(seq: str) -> tuple[tuple[int, int, int], bool]:
    """Axis indices and extrinsic flag of a Tait-Bryan sequence such as ``'xyz'`` or ``'ZYX'``."""
    if (
        not isinstance(seq, str)
        or len(seq) != 3
        or not (seq.islower() or seq.isupper())
        or sorted(seq.lower()) != list(_AXES)
    ):
        raise InputError(
            f'seq must be three distinct axes, all lower case (extrinsic) or all upper case '
            f"(intrinsic), e.g. 'xyz' or 'ZYX'; got {seq!r}"
        )
    i, j, k = (_AXES.index(c) for c in seq.lower())
    return (i, j, k), seq.islower()


def _axis_rotation(axis: int, angle_rad: Tensor) -> Tensor:
    """(B, 3, 3) rotations by ``angle_rad`` (B,) about the coordinate axis ``axis``."""
    c, s = torch.cos(angle_rad), torch.sin(angle_rad)
    one, zero = torch.ones_like(c), torch.zeros_like(c)
    if axis == 0:
        rows = [one, zero, zero, zero, c, -s, zero, s, c]
    elif axis == 1:
        rows = [c, zero, s, zero, one, zero, -s, zero, c]
    else:
        rows = [c, -s, zero, s, c, zero, zero, zero, one]
    return torch.stack(rows, dim=-1).reshape(*c.shape, 3, 3)


def euler_to_rotmat(angles_deg: Tensor, seq: str = 'xyz') -> Tensor:
    """Rotation matrices from Euler angles, matching ``scipy Rotation.from_euler(seq, degrees)``.

    Args:
        angles_deg: (B, 3) angles (degrees), in the order of ``seq``.
        seq: Tait-Bryan sequence; lower case is extrinsic (``'xyz'``: ``R = Rz Ry Rx``), upper
            case intrinsic (``'XYZ'``: ``R = Rx Ry Rz``).

    Returns:
        (B, 3, 3) rotation matrices.
    """
    check_shapes(('angles_deg', angles_deg, 'B 3'))
    axes, extrinsic = _parse_seq(seq)
    angles = torch.deg2rad(angles_deg)
    mats = [_axis_rotation(axis, angles[..., n]) for n, axis in enumerate(axes)]
    if extrinsic:
        mats.reverse()
    return mats[0] @ mats[1] @ mats[2]


def _intrinsic_angles(
    R: Tensor, axes: tuple[int, int, int], zero_first: bool
) -> tuple[Tensor, Tensor, Tensor]:
    """Angles (rad) of ``R = R_i(a) R_j(b) R_k(c)`` for distinct axes ``(i, j, k)``.

    In gimbal lock (``|b|`` = 90 deg) only ``a +- c`` is defined; ``a`` (``zero_first``) or ``c``
    is then set to zero.
    """
    i, j, k = axes
    parity = 1.0 if (j - i) % 3 == 1 else -1.0
    cos_b = torch.sqrt(R[..., i, i] ** 2 + R[..., i, j] ** 2)
    b = torch.atan2(parity * R[..., i, k], cos_b)
    a = torch.atan2(-parity * R[..., j, k], R[..., k, k])
    c = torch.atan2(-parity * R[..., i, j], R[..., i, i])
    # Below sqrt(eps) the two-angle formulas lose more accuracy than zeroing one angle costs.
    locked = cos_b < math.sqrt(torch.finfo(R.dtype).eps)
    zero = torch.zeros_like(a)
    if zero_first:
        a = torch.where(locked, zero, a)
        c = torch.where(locked, torch.atan2(parity * R[..., j, i], R[..., j, j]), c)
    else:
        a = torch.where(locked, torch.atan2(parity * R[..., k, j], R[..., j, j]), a)
        c = torch.where(locked, zero, c)
    return a, b, c


def rotmat_to_euler(R: Tensor, seq: str = 'xyz') -> Tensor:
    """Euler angles of rotation matrices, matching ``scipy Rotation.as_euler(seq, degrees)``.

    The middle angle lies in [-90, 90], the others in [-180, 180]. In gimbal lock the third angle
    is set to zero, as scipy does.

    Args:
        R: (B, 3, 3) rotation matrices (float32 or float64).
        seq: Tait-Bryan sequence, see :func:`euler_to_rotmat`.

    Returns:
        (B, 3) angles (degrees), in the order of ``seq``.
    """
    check_shapes(('R', R, 'B 3 3'))
    axes, extrinsic = _parse_seq(seq)
    if extrinsic:
        # Extrinsic (i, j, k) with angles (a, b, c) is intrinsic (k, j, i) with (c, b, a).
        c, b, a = _intrinsic_angles(R, axes[::-1], zero_first=True)
    else:
        a, b, c = _intrinsic_angles(R, axes, zero_first=False)
    return torch.rad2deg(torch.stack([a, b, c], dim=-1))


# --------------------------------------------------------------------------------------------
# Rigid transforms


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
    work = _work_dtype(src.dtype)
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


# --------------------------------------------------------------------------------------------
# Sampling and neighbours


def farthest_point_sample(
    points: Tensor,
    m: int,
    start: str = 'first',
    generator: torch.Generator | None = None,
) -> Tensor:
    """Greedy farthest point sampling.

    Each pick is the point farthest from those already picked (ties: lowest index), so the
    result is deterministic given the start point.

    Args:
        points: (B, N, 3) points.
        m: Number of samples, 1 <= m <= N.
        start: ``'first'`` starts every cloud at index 0, ``'random'`` at a uniformly drawn
            index (from ``generator`` if given, else torch's global generator).
        generator: Random generator for ``start='random'``.

    Returns:
        (B, m) long indices into ``points``, distinct within each cloud.
    """
    sizes = check_shapes(('points', points, 'B N 3'))
    batch, n = sizes['B'], sizes['N']
    if not 1 <= m <= n:
        raise InputError(f'm must be in [1, N={n}], got {m}')
    if start not in ('first', 'random'):
        raise InputError(f"start must be 'first' or 'random', got {start!r}")
    device = points.device
    pts = points.detach().to(_work_dtype(points.dtype))
    if start == 'first':
        current = torch.zeros(batch, dtype=torch.long, device=device)
    else:
        draw_device = generator.device if generator is not None else device
        current = torch.randint(n, (batch,), generator=generator, device=draw_device).to(device)
    rows = torch.arange(batch, device=device)
    picked = torch.empty(batch, m, dtype=torch.long, device=device)
    min_sq_dist = torch.full((batch, n), math.inf, dtype=pts.dtype, device=device)
    for s in range(m):
        picked[:, s] = current
        sq_dist = ((pts - pts[rows, current][:, None, :]) ** 2).sum(dim=-1)
        min_sq_dist = torch.minimum(min_sq_dist, sq_dist)
        current = min_sq_dist.argmax(dim=-1)
    return picked


def gather_points(points: Tensor, idx: Tensor) -> Tensor:
    """Index per-cloud features with per-cloud indices.

    Args:
        points: (B, N, C) points or features.
        idx: (B, M) or (B, M, k) long indices into N.

    Returns:
        (B, M, C) or (B, M, k, C).
    """
    check_shapes(('points', points, 'B N C'))
    if not isinstance(idx, Tensor) or idx.ndim not in (2, 3) or idx.shape[0] != points.shape[0]:
        shape = tuple(idx.shape) if isinstance(idx, Tensor) else type(idx).__name__
        raise InputError(
            f'idx must have shape (B, M) or (B, M, k) with B={points.shape[0]}, got {shape}'
        )
    if idx.dtype not in (torch.long, torch.int32):
        raise InputError(f'idx must be an integer tensor, got {idx.dtype}')
    batch, n, channels = points.shape
    # (Not inside torch.compile: the check would break the graph.)
    if idx.numel() and not torch.compiler.is_compiling():
        low, high = (int(v) for v in torch.aminmax(idx))
        if low < 0 or high >= n:
            raise InputError(f'idx must lie in [0, {n}), got values in [{low}, {high}]')
    # One index_select of rows of the flattened (B * N, C) points: on a CPU many times faster
    # than advanced indexing or torch.gather with an expanded index (benchmarks/bench_model.py).
    offsets = torch.arange(batch, device=points.device).view(-1, *[1] * (idx.ndim - 1)) * n
    flat = (idx.long() + offsets).reshape(-1)
    return points.reshape(batch * n, channels).index_select(0, flat).view(*idx.shape, channels)


def knn(query: Tensor, points: Tensor, k: int, search: str = 'auto') -> tuple[Tensor, Tensor]:
    """The k nearest neighbours of each query point.

    Candidates are found without gradient. Where a gradient can flow (grad mode on and an input
    that requires it) the returned distances are recomputed exactly from the gathered
    neighbours, so they are differentiable and not subject to cancellation; otherwise the k-d
    tree's own float64 distances are returned, cast to the input's dtype.

    Args:
        query: (B, M, 3) query points.
        points: (B, N, 3) points searched.
        k: Number of neighbours, 1 <= k <= N.
        search: ``'kdtree'`` (scipy, CPU tensors only), ``'matmul'`` (centred squared-distance
            matmul and top-k, any device) or ``'auto'``: the k-d tree for finite CPU input
            (4-6x faster at 717 points), the matmul otherwise.

    Returns:
        ``(dist (B, M, k), idx (B, M, k) long)``: Euclidean distances sorted ascending and
        indices into ``points``.
    """
    sizes = check_shapes(('query', query, 'B M 3'), ('points', points, 'B N 3'))
    if not 1 <= k <= sizes['N']:
        raise InputError(f'k must be in [1, N={sizes["N"]}], got {k}')
    if search not in ('auto', 'kdtree', 'matmul'):
        raise InputError(f"search must be 'auto', 'kdtree' or 'matmul', got {search!r}")
    differentiable = torch.is_grad_enabled() and (query.requires_grad or points.requires_grad)
    with torch.no_grad():
        finite_cpu = (
            points.device.type == 'cpu'
            and bool(torch.isfinite(points).all())
            and bool(torch.isfinite(query).all())
        )
        if search == 'kdtree' and not finite_cpu:
            raise InputError('the k-d tree search needs finite points in CPU tensors')
        if search == 'kdtree' or (search == 'auto' and finite_cpu):
            tree_dist, idx = _knn_kdtree(query, points, k)
            if not differentiable:
                return tree_dist.to(query.dtype), idx
        else:
            idx = _knn_indices_matmul(query, points, k)
    dist = torch.linalg.vector_norm(gather_points(points, idx) - query[..., None, :], dim=-1)
    dist, order = dist.sort(dim=-1, stable=True)
    return dist, idx.gather(-1, order)


def _knn_indices_matmul(query: Tensor, points: Tensor, k: int) -> Tensor:
    """Candidate search of :func:`knn` on any device: squared-distance matmul and top-k.

    Args:
        query: (B, M, 3).
        points: (B, N, 3).
        k: Number of neighbours, 1 <= k <= N.

    Returns:
        (B, M, k) long indices, nearest first.
    """
    work = _work_dtype(points.dtype)
    centre = points.to(work).mean(dim=-2, keepdim=True)
    q, p = query.to(work) - centre, points.to(work) - centre
    sq_dist = (
        (q * q).sum(dim=-1)[..., :, None]
        + (p * p).sum(dim=-1)[..., None, :]
        - 2 * q @ p.transpose(-1, -2)
    )
    return sq_dist.topk(k, dim=-1, largest=False, sorted=True).indices


_KDTREE_QUERIES_PER_WORKER = 4096
"""Query points per scipy worker thread (at least one, at most torch's threads): for fewer, the
threads' start-up costs more than they save (at 717 points: 1.4 ms with one worker, 1.8 ms with
two)."""


def _knn_kdtree(query: Tensor, points: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """CPU candidate search of :func:`knn` with scipy's k-d tree, in float64.

    On a CPU this is 4-6x faster than the distance matmul and top-k for the network's 717-point
    clouds (``benchmarks/profile_step.py``) and needs O(N k) memory instead of O(N M).

    Args:
        query: (B, M, 3) CPU tensor.
        points: (B, N, 3) CPU tensor.
        k: Number of neighbours, 1 <= k <= N.

    Returns:
        ``(dist (B, M, k) float64, idx (B, M, k) long)``, nearest first.
    """
    queries = query.detach().to(torch.float64).numpy()
    clouds = points.detach().to(torch.float64).numpy()
    workers = max(1, min(torch.get_num_threads(), queries.shape[1] // _KDTREE_QUERIES_PER_WORKER))
    out_dist = np.empty((queries.shape[0], queries.shape[1], k), dtype=np.float64)
    out_idx = np.empty((queries.shape[0], queries.shape[1], k), dtype=np.int64)
    for b in range(queries.shape[0]):
        dist, nearest = cKDTree(clouds[b]).query(queries[b], k=k, workers=workers)
        out_dist[b] = np.asarray(dist).reshape(queries.shape[1], k)
        out_idx[b] = np.asarray(nearest).reshape(queries.shape[1], k)
    return torch.from_numpy(out_dist), torch.from_numpy(out_idx)


def ball_query_from_knn(dist: Tensor, idx: Tensor, radius: float) -> Tensor:
    """Apply the ball-query radius rule to a precomputed :func:`knn` result.

    Args:
        dist: (B, M, k) neighbour distances, sorted ascending.
        idx: (B, M, k) neighbour indices.
        radius: Ball radius (same unit as the points); neighbours with ``dist <= radius`` count.

    Returns:
        (B, M, k) indices: the neighbours within the radius, the remaining slots filled with the
        nearest neighbour's index (PointNet++ semantics; used even when it lies outside).
    """
    check_shapes(('dist', dist, 'B M k'), ('idx', idx, 'B M k'))
    if not radius > 0:
        raise InputError(f'radius must be positive, got {radius}')
    return torch.where(dist <= radius, idx, idx[..., :1])


def ball_query(query: Tensor, points: Tensor, radius: float, k: int) -> Tensor:
    """The k nearest neighbours within a radius (ball query).

    Args:
        query: (B, M, 3) query points.
        points: (B, N, 3) points searched.
        radius: Ball radius (same unit as the points).
        k: Neighbours per query, 1 <= k <= N.

    Returns:
        (B, M, k) long indices into ``points``, see :func:`ball_query_from_knn`.
    """
    dist, idx = knn(query, points, k)
    return ball_query_from_knn(dist, idx, radius)


# --------------------------------------------------------------------------------------------
# Normals, features, distances


def estimate_normals(points: Tensor, k: int = 16, viewpoint: Tensor | None = None) -> Tensor:
    """Normals by PCA over each point's k nearest neighbours (the point itself included).

    Args:
        points: (B, N, 3) points.
        k: Neighbourhood size, 3 <= k <= N.
        viewpoint: (B, 3) sensor positions; normals are flipped to face them. None: normals
            point away from each cloud's centroid (suits closed, roughly convex shapes).

    Returns:
        (B, N, 3) unit normals (eigenvector of the smallest covariance eigenvalue).
    """
    sizes = check_shapes(('points', points, 'B N 3'))
    if viewpoint is not None:
        check_shapes(('points', points, 'B N 3'), ('viewpoint', viewpoint, 'B 3'))
    if not 3 <= k <= sizes['N']:
        raise InputError(f'k must be in [3, N={sizes["N"]}], got {k}')
    pts = points.to(_work_dtype(points.dtype))
    _, idx = knn(pts, pts, k)
    nbrs = gather_points(pts, idx)
    centred = nbrs - nbrs.mean(dim=-2, keepdim=True)
    cov = centred.transpose(-1, -2) @ centred / k
    normals = torch.linalg.eigh(cov).eigenvectors[..., 0]
    if viewpoint is None:
        towards = pts - pts.mean(dim=-2, keepdim=True)
    else:
        towards = viewpoint.to(pts.dtype)[..., None, :] - pts
    flip = (normals * towards).sum(dim=-1, keepdim=True) < 0
    normals = torch.where(flip, -normals, normals)
    normals = normals / torch.linalg.vector_norm(normals, dim=-1, keepdim=True).clamp_min(1e-12)
    return normals.to(points.dtype)


def _angle(a: Tensor, b: Tensor) -> Tensor:
    """Angle (rad, in [0, pi]) between vectors along the last dimension; 0 if either is zero."""
    sin_part = torch.linalg.vector_norm(torch.cross(a, b, dim=-1), dim=-1)
    cos_part = (a * b).sum(dim=-1)
    # atan2(0, 0) has a NaN gradient; atan2(0, 1) has the same value and a zero one.
    undefined = (sin_part == 0) & (cos_part == 0)
    return torch.atan2(sin_part, torch.where(undefined, torch.ones_like(cos_part), cos_part))


def point_pair_features(p: Tensor, n: Tensor, nbr_p: Tensor, nbr_n: Tensor) -> Tensor:
    """Point pair features (Drost et al., as used by RPMNet) of each point with its neighbours.

    With ``d = m - p`` for neighbour ``m``: ``(angle(n_p, d), angle(n_m, d), angle(n_p, n_m),
    |d|)``. Invariant under rigid motions.

    Args:
        p: (B, N, 3) reference points.
        n: (B, N, 3) their unit normals.
        nbr_p: (B, N, k, 3) neighbour points.
        nbr_n: (B, N, k, 3) neighbour unit normals.

    Returns:
        (B, N, k, 4) features: three angles (rad, in [0, pi]) and a distance (points' unit).
    """
    check_shapes(
        ('p', p, 'B N 3'),
        ('n', n, 'B N 3'),
        ('nbr_p', nbr_p, 'B N k 3'),
        ('nbr_n', nbr_n, 'B N k 3'),
    )
    d = nbr_p - p[..., None, :]
    n_p = n[..., None, :].expand_as(nbr_n)
    return torch.stack(
        [
            _angle(n_p, d),
            _angle(nbr_n, d),
            _angle(n_p, nbr_n),
            torch.linalg.vector_norm(d, dim=-1),
        ],
        dim=-1,
    )


def chamfer_distance(a: Tensor, b: Tensor) -> Tensor:
    """Symmetric chamfer distance: mean squared nearest-neighbour distance a->b plus b->a.

    Args:
        a: (B, N, 3) points.
        b: (B, M, 3) points.

    Returns:
        (B,) distances (squared unit of the points).
    """
    check_shapes(('a', a, 'B N 3'), ('b', b, 'B M 3'))
    dist_ab, _ = knn(a, b, 1)
    dist_ba, _ = knn(b, a, 1)
    return (dist_ab[..., 0] ** 2).mean(dim=-1) + (dist_ba[..., 0] ** 2).mean(dim=-1)
