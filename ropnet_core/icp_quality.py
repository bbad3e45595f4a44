"""Point-to-plane system of ICP and what it tells: information matrix, condition, fit.

The Huber-weighted 6x6 Gauss-Newton system of the point-to-plane residuals (rotation about the
centroid of the matched target points, scaled by their RMS arm), its normalised form, the
information matrix that tells how well the matched geometry constrains each degree of freedom,
the condition ratio of that matrix, and the fitness / inlier RMSE of an alignment.
:mod:`ropnet_core.refine` steps with this system and re-exports the public names.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ropnet_core.preprocess import query_workers

__all__ = ['alignment_quality', 'condition_ratio', 'point_to_plane_information']

_MIN_CORRESPONDENCES = 6


def _quality(dist: np.ndarray, fitness_dist: float) -> tuple[float, float]:
    inliers = dist <= fitness_dist
    count = int(inliers.sum())
    if count == 0:
        return 0.0, float('inf')
    return count / dist.shape[0], float(np.sqrt(np.mean(dist[inliers] ** 2)))


def condition_ratio(information: np.ndarray) -> float:
    """Smallest over largest eigenvalue of a (6, 6) information matrix, in [0, 1].

    Near 0 when the matched geometry leaves a direction unconstrained (a plane, a corridor, a
    sphere); 0 for a zero or non-finite matrix, never NaN.
    """
    information = np.asarray(information, dtype=np.float64)
    if information.shape != (6, 6) or not np.isfinite(information).all():
        return 0.0
    eigenvalues = np.linalg.eigvalsh(0.5 * (information + information.T))
    if not eigenvalues[-1] > 0:
        return 0.0
    return float(min(max(eigenvalues[0], 0.0) / eigenvalues[-1], 1.0))


def _plane_system(
    p: np.ndarray, q: np.ndarray, n: np.ndarray, delta: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Gauss-Newton system of the point-to-plane residuals ``n . (p - q)``.

    Rotation is about the centroid of ``q``, its columns scaled by the RMS arm so the 6x6
    system is well conditioned whatever the units and offset of the clouds.

    Args:
        p: (K, 3) moved source points.
        q: (K, 3) their target correspondences.
        n: (K, 3) unit target normals.
        delta: Huber threshold on the residual (same unit as the points).

    Returns:
        ``(A (6, 6), b (6,), centre (3,), spread)`` with ``A = J^T W J``, ``b = J^T W r``.
    """
    residual = np.einsum('ij,ij->i', p - q, n)
    centre = q.mean(axis=0)
    arm = p - centre
    spread = float(np.sqrt(np.mean(np.einsum('ij,ij->i', arm, arm)))) or 1.0
    J = np.concatenate([np.cross(arm, n) / spread, n], axis=1)
    abs_r = np.abs(residual)
    weight = np.where(abs_r <= delta, 1.0, delta / np.maximum(abs_r, 1e-300))
    Jw = J * weight[:, None]
    return Jw.T @ J, Jw.T @ residual, centre, spread


def _information(p: np.ndarray, q: np.ndarray, n: np.ndarray, delta: float) -> np.ndarray:
    """(6, 6) ``J^T W J / sum(W)`` of :func:`_plane_system`; zeros under six matches."""
    if p.shape[0] < _MIN_CORRESPONDENCES:
        return np.zeros((6, 6))
    A = _plane_system(p, q, n, delta)[0]
    # sum(W) is the trace of the translation block (unit normals).
    return A / max(float(np.trace(A[3:, 3:])), 1e-300)


def point_to_plane_information(
    source: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    T_target_source: np.ndarray,
    *,
    max_corr_dist: float,
    huber_delta: float | None = None,
    target_tree: cKDTree | None = None,
) -> np.ndarray:
    """Point-to-plane information matrix of ``source`` moved by ``T_target_source``.

    The same matrix as :attr:`ICPResult.information`, for an estimate that was not refined.

    Args:
        source: (N, 3) source points (m).
        target: (M, 3) target points (m).
        target_normals: (M, 3) unit normals of ``target``.
        T_target_source: (4, 4) the estimate to judge.
        max_corr_dist: farther nearest neighbours are no correspondence (m).
        huber_delta: Huber threshold on the plane residual (m); None = a third of the gate.
        target_tree: k-d tree over ``target`` (built here when None).

    Returns:
        (6, 6) float64 ``J^T W J / sum(W)``; zeros when fewer than six points matched.
    """
    source = np.asarray(source, dtype=np.float64)
    T = np.asarray(T_target_source, dtype=np.float64)
    tree = cKDTree(target) if target_tree is None else target_tree
    moved = source @ T[:3, :3].T + T[:3, 3]
    dist, idx = tree.query(
        moved, k=1, distance_upper_bound=max_corr_dist, workers=query_workers(moved.shape[0])
    )
    matched = dist <= max_corr_dist
    delta = max_corr_dist / 3.0 if huber_delta is None else huber_delta
    return _information(
        moved[matched],
        np.asarray(target, dtype=np.float64)[idx[matched]],
        np.asarray(target_normals, dtype=np.float64)[idx[matched]],
        delta,
    )


def alignment_quality(
    source: np.ndarray, target_tree: cKDTree, T_target_source: np.ndarray, fitness_dist: float
) -> tuple[float, float]:
    """Fitness and inlier RMSE of ``source`` moved by ``T_target_source`` against the target.

    Args:
        source: (N, 3) source points.
        target_tree: k-d tree over the target points.
        T_target_source: (4, 4) transform.
        fitness_dist: a source point within this distance of the target is an inlier.

    Returns:
        ``(fitness, inlier_rmse)``: inlier fraction in [0, 1] and RMS inlier distance
        (``inf`` without inliers).
    """
    if source.shape[0] == 0:
        return 0.0, float('inf')
    moved = source @ T_target_source[:3, :3].T + T_target_source[:3, 3]
    dist, _ = target_tree.query(
        moved, k=1, distance_upper_bound=fitness_dist, workers=query_workers(moved.shape[0])
    )
    return _quality(dist, fitness_dist)
