"""Batched neighbour search and sampling: k nearest neighbours, ball query, farthest point
sampling, gathering.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from ropnet_core.errors import InputError
from ropnet_core.shape_checks import check_shapes, work_dtype

__all__ = ['ball_query', 'ball_query_from_knn', 'farthest_point_sample', 'gather_points', 'knn']

_KDTREE_QUERIES_PER_WORKER = 4096
"""Query points per scipy worker thread (at least one, at most torch's threads): for fewer, the
threads' start-up costs more than they save (at 717 points: 1.4 ms with one worker, 1.8 ms with
two)."""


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
    pts = points.detach().to(work_dtype(points.dtype))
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
    work = work_dtype(points.dtype)
    centre = points.to(work).mean(dim=-2, keepdim=True)
    q, p = query.to(work) - centre, points.to(work) - centre
    sq_dist = (
        (q * q).sum(dim=-1)[..., :, None]
        + (p * p).sum(dim=-1)[..., None, :]
        - 2 * q @ p.transpose(-1, -2)
    )
    return sq_dist.topk(k, dim=-1, largest=False, sorted=True).indices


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
