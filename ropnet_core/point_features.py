"""Batched per-point features: PCA normals, point pair features, the Chamfer distance."""

from __future__ import annotations

import torch
from torch import Tensor

from ropnet_core.errors import InputError
from ropnet_core.neighbours import gather_points, knn
from ropnet_core.shape_checks import check_shapes, work_dtype

__all__ = ['chamfer_distance', 'estimate_normals', 'point_pair_features']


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
    pts = points.to(work_dtype(points.dtype))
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
