"""Frames a pair can be given in: random world frames (a protocol) and a canonical frame.

A sensor's frame is arbitrary, so a registration method must give the same relative motion
whatever world frame the pair is expressed in. Two tools for that:

* :func:`random_frame` / :func:`pair_in_frame` (numpy, float64): put a pair in a world frame
  ``G`` (a Haar-uniform rotation and an offset). Both clouds move by ``G`` and the ground truth
  is conjugated exactly, ``T' = G T G^-1``: the relative motion is unchanged. It is the
  random-frame evaluation protocol (``ropnet-make-pairs --random-frame``, ``ropnet-eval
  --random-frame``) and the SO(3) training augmentation (``PairConfig.random_frame``).
* :func:`canonical_frame` (torch, batched): a frame computed from a cloud alone, equivariant
  with it: for any rigid ``G``, ``canonical_frame(G Y) = canonical_frame(Y) G^-1``, so a pair
  expressed in the target's canonical frame looks the same whatever frame it came in. The
  network runs there when ``ModelConfig.frame`` is ``'canonical'``.

The canonical frame is the target's centroid and principal axes (largest variance first). Each
axis's sign makes the third moment of the points along it positive; the third axis is the cross
product of the first two (a rotation, never a reflection). Where two variances are nearly equal
(ratio above ``degenerate_ratio``) their axes are not defined by the covariance, and the
direction of the equivariant vector ``mean(d |d|^2)`` (``d`` the centred points) projected
into their plane fixes them instead; a cloud symmetric in that plane looks alike in every such
choice, which is what makes any one of them good enough.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor

from ropnet_core.errors import InputError

__all__ = [
    'DEGENERATE_RATIO',
    'canonical_frame',
    'conjugate',
    'pair_in_frame',
    'random_frame',
    'transform_cloud',
]

DEGENERATE_RATIO = 0.9
"""Two principal variances closer than this ratio (smaller / larger) count as equal."""


def random_frame(rng: np.random.Generator, offset_max: float = 1.0) -> np.ndarray:
    """A random world frame: a rotation uniform on SO(3) (Haar) and a uniform offset.

    Args:
        rng: the only source of randomness.
        offset_max: each offset coordinate is U[-offset_max, offset_max] (>= 0).

    Returns:
        (4, 4) float64 rigid transform ``G``.
    """
    if not offset_max >= 0.0:
        raise InputError(f'offset_max must be >= 0, got {offset_max}')
    G = np.eye(4)
    G[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    G[:3, 3] = rng.uniform(-offset_max, offset_max, 3)
    return G


def conjugate(T: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``G T G^-1`` for (..., 4, 4) rigid transforms, in float64.

    ``T`` maps source points into the target frame; after both clouds are moved by ``G`` the
    same motion is ``G T G^-1``.
    """
    T = np.asarray(T, dtype=np.float64)
    G = np.asarray(G, dtype=np.float64)
    G_inv = np.eye(4)
    G_inv[:3, :3] = G[:3, :3].T
    G_inv[:3, 3] = -G[:3, :3].T @ G[:3, 3]
    return G @ T @ G_inv


def transform_cloud(G: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """Move an (N, 3) or (N, 6) cloud (xyz, then unit normals) by the (4, 4) rigid ``G``.

    Returns a float64 array of the same shape: ``p' = R p + t``, ``n' = R n``.
    """
    cloud = np.asarray(cloud, dtype=np.float64)
    if cloud.ndim != 2 or cloud.shape[1] not in (3, 6):
        raise InputError(f'cloud must be (N, 3) or (N, 6), got {cloud.shape}')
    rotation = np.asarray(G, dtype=np.float64)[:3, :3]
    moved = cloud.copy()
    moved[:, :3] = cloud[:, :3] @ rotation.T + G[:3, 3]
    if cloud.shape[1] == 6:
        moved[:, 3:] = cloud[:, 3:] @ rotation.T
    return moved


def pair_in_frame(
    src: np.ndarray, tgt: np.ndarray, T_gt: np.ndarray, G: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A pair expressed in the world frame ``G``: both clouds moved by it, ``T_gt`` conjugated.

    Args:
        src: (N, 3) or (N, 6) source cloud.
        tgt: (M, 3) or (M, 6) target cloud.
        T_gt: (4, 4) ``T_target_source``.
        G: (4, 4) rigid transform into the new frame.

    Returns:
        ``(src', tgt', T_gt')`` in float64; ``T_gt' = G T_gt G^-1`` maps ``src'`` onto
        ``tgt'`` exactly as ``T_gt`` mapped ``src`` onto ``tgt``.
    """
    return transform_cloud(G, src), transform_cloud(G, tgt), conjugate(T_gt, G)


def _sign_fixed(axis: Tensor, centred: Tensor) -> Tensor:
    """(B, 3) axes flipped where the points' third moment along them is negative."""
    moment = ((centred @ axis[..., None])[..., 0] ** 3).sum(dim=1)
    return torch.where(moment[:, None] < 0, -axis, axis)


def _in_plane(reference: Tensor, normal: Tensor, fallback: Tensor) -> Tensor:
    """(B, 3) unit direction of ``reference`` projected onto the plane normal to ``normal``;
    ``fallback`` where that projection is (nearly) zero."""
    projected = reference - (reference * normal).sum(-1, keepdim=True) * normal
    length = projected.norm(dim=-1, keepdim=True)
    scale = reference.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    return torch.where(length > 1e-6 * scale, projected / length.clamp_min(1e-30), fallback)


def canonical_frame(points: Tensor, degenerate_ratio: float = DEGENERATE_RATIO) -> Tensor:
    """The canonical frame of each cloud (see the module docstring).

    Args:
        points: (B, N, 3) clouds, N >= 3.
        degenerate_ratio: principal variances closer than this ratio count as equal.

    Returns:
        (B, 4, 4) rigid transforms ``C`` (same dtype and device as ``points``) mapping each
        cloud into its canonical frame: ``p_c = R (p - centroid)``; for any rigid ``G``,
        ``canonical_frame(G Y) = canonical_frame(Y) @ inv(G)`` (up to ties).
    """
    if points.ndim != 3 or points.shape[-1] != 3 or points.shape[1] < 3:
        raise InputError(f'points must be (B, N >= 3, 3), got {tuple(points.shape)}')
    x = points.detach().double()
    centroid = x.mean(dim=1)
    centred = x - centroid[:, None]
    covariance = centred.transpose(1, 2) @ centred / x.shape[1]
    variances, vectors = torch.linalg.eigh(covariance)  # ascending
    first, second, third = vectors[..., 2], vectors[..., 1], vectors[..., 0]
    v1, v2, v3 = variances[:, 2], variances[:, 1], variances[:, 0]
    # An equivariant direction that settles axes the covariance leaves free.
    skew = (centred * (centred**2).sum(-1, keepdim=True)).mean(dim=1)
    top_tied = (v2 > degenerate_ratio * v1)[:, None]
    low_tied = (v3 > degenerate_ratio * v2)[:, None] & ~top_tied
    first = torch.where(top_tied, _in_plane(skew, third, first), first)
    first = _sign_fixed(first, centred)
    second = torch.where(low_tied, _in_plane(skew, first, second), second)
    second = second - (second * first).sum(-1, keepdim=True) * first
    second = _sign_fixed(second / second.norm(dim=-1, keepdim=True), centred)
    rotation = torch.stack([first, second, torch.linalg.cross(first, second)], dim=1)
    C = torch.zeros(x.shape[0], 4, 4, dtype=torch.float64, device=points.device)
    C[:, :3, :3] = rotation
    C[:, :3, 3] = -(rotation @ centroid[..., None])[..., 0]
    C[:, 3, 3] = 1.0
    return C.to(points.dtype)
