"""Refinement of a coarse registration: point-to-plane ICP (Gauss-Newton) and alignment quality.

Correspondences come from a scipy ``cKDTree`` over the target (built once per prepared cloud;
large queries use all cores), gated coarse to fine. Each iteration linearises the rotation
about the centroid of the matched target points (small-angle), weights residuals with Huber,
solves the 6x6 normal equations and applies the exact rotation of the step, so the estimate
stays a rigid motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ropnet_core.errors import InputError
from ropnet_core.preprocess import query_workers

__all__ = [
    'ICPResult',
    'alignment_quality',
    'point_to_plane_icp',
    'rotation_from_vector',
]

_MIN_CORRESPONDENCES = 6


@dataclass(frozen=True)
class ICPResult:
    """Outcome of :func:`point_to_plane_icp`.

    Attributes:
        T_target_source: (4, 4) float64 refined transform.
        fitness: fraction of source points within ``fitness_dist`` of the target after it.
        inlier_rmse: RMS point-to-point distance of those inliers (same unit as the points);
            ``inf`` when there are none.
        initial_fitness: the same fraction at the starting transform.
        initial_rmse: the same RMSE at the starting transform.
        num_iters: Gauss-Newton steps taken.
        converged: the last step was below the tolerances.
    """

    T_target_source: np.ndarray
    fitness: float
    inlier_rmse: float
    initial_fitness: float
    initial_rmse: float
    num_iters: int
    converged: bool


def rotation_from_vector(omega: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the rotation vector ``omega`` (rad), by Rodrigues' formula."""
    angle = float(np.linalg.norm(omega))
    if angle < 1e-12:
        return np.eye(3)
    k = omega / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def _quality(dist: np.ndarray, fitness_dist: float) -> tuple[float, float]:
    inliers = dist <= fitness_dist
    count = int(inliers.sum())
    if count == 0:
        return 0.0, float('inf')
    return count / dist.shape[0], float(np.sqrt(np.mean(dist[inliers] ** 2)))


def alignment_quality(source: np.ndarray, target_tree: cKDTree, T_target_source: np.ndarray,
                      fitness_dist: float) -> tuple[float, float]:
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
    dist, _ = target_tree.query(moved, k=1, distance_upper_bound=fitness_dist,
                                workers=query_workers(moved.shape[0]))
    return _quality(dist, fitness_dist)


def point_to_plane_icp(
    source: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    T_init: np.ndarray,
    *,
    max_corr_dist: float,
    fitness_dist: float,
    final_corr_dist: float | None = None,
    max_iters: int = 10,
    huber_delta: float | None = None,
    target_tree: cKDTree | None = None,
    rotation_tol_rad: float = 1e-4,
    translation_tol: float | None = None,
) -> ICPResult:
    """Point-to-plane ICP from ``T_init``: minimise ``sum rho(n_j . (R p_i + t - q_j))``.

    Coarse to fine: correspondences are gated at ``max_corr_dist`` (wide enough to converge
    from a rough start) until the steps converge or half the iterations are spent, then at
    ``final_corr_dist`` (tight enough to ignore what does not overlap).

    Args:
        source: (N, 3) source points (m).
        target: (M, 3) target points (m).
        target_normals: (M, 3) unit normals of ``target``.
        T_init: (4, 4) starting estimate of ``T_target_source``.
        max_corr_dist: gate of the first stage: farther nearest neighbours are no
            correspondence (m).
        fitness_dist: inlier distance of the reported fitness and RMSE (m).
        final_corr_dist: gate of the second stage (m); None = one stage at ``max_corr_dist``.
        max_iters: most Gauss-Newton steps of both stages together.
        huber_delta: Huber threshold on the plane residual (m); None = a third of the gate.
        target_tree: k-d tree over ``target`` (built here when None).
        rotation_tol_rad: convergence when the step rotates less than this ...
        translation_tol: ... and translates less than this (m); None = ``1e-3`` of the
            final gate.

    Returns:
        :class:`ICPResult`; fitness and RMSE are measured at the returned transform.

    Raises:
        InputError: inconsistent shapes or a non-finite ``T_init``.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    target_normals = np.asarray(target_normals, dtype=np.float64)
    T = np.array(T_init, dtype=np.float64)
    if source.ndim != 2 or source.shape[1] != 3 or target.ndim != 2 or target.shape[1] != 3:
        raise InputError(f'source and target must be (N, 3), got {source.shape}, {target.shape}')
    if target_normals.shape != target.shape:
        raise InputError(f'target_normals must match target {target.shape}, got '
                         f'{target_normals.shape}')
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError('T_init must be a finite (4, 4) matrix')
    final_gate = max_corr_dist if final_corr_dist is None else final_corr_dist
    if not (max_corr_dist > 0 and fitness_dist > 0 and final_gate > 0):
        raise InputError('max_corr_dist, final_corr_dist and fitness_dist must be positive')
    tree = cKDTree(target) if target_tree is None else target_tree
    trans_tol = 1e-3 * final_gate if translation_tol is None else translation_tol
    workers = query_workers(source.shape[0])

    gate = max_corr_dist
    initial = (0.0, float('inf'))
    quality = initial
    converged = False
    steps = 0
    # One nearest-neighbour query per pass serves both the step and the quality at the current
    # estimate; the last pass only measures.
    for it in range(max_iters + 1):
        if gate != final_gate and (converged or 2 * it >= max_iters):
            gate, converged = final_gate, False
        moved = source @ T[:3, :3].T + T[:3, 3]
        dist, idx = tree.query(moved, k=1, distance_upper_bound=max(gate, fitness_dist),
                               workers=workers)
        quality = _quality(dist, fitness_dist) if source.shape[0] else initial
        if it == 0:
            initial = quality
        if converged or it == max_iters:
            break
        matched = dist <= gate
        if int(matched.sum()) < _MIN_CORRESPONDENCES:
            break
        p = moved[matched]
        q = target[idx[matched]]
        n = target_normals[idx[matched]]
        residual = np.einsum('ij,ij->i', p - q, n)

        # Rotation about the matched centroid, its columns scaled by the spread so the 6x6
        # system is well conditioned whatever the units and offset of the clouds.
        centre = q.mean(axis=0)
        arm = p - centre
        spread = float(np.sqrt(np.mean(np.einsum('ij,ij->i', arm, arm)))) or 1.0
        J = np.concatenate([np.cross(arm, n) / spread, n], axis=1)
        delta = gate / 3.0 if huber_delta is None else huber_delta
        abs_r = np.abs(residual)
        weight = np.where(abs_r <= delta, 1.0, delta / np.maximum(abs_r, 1e-300))
        Jw = J * weight[:, None]
        A = Jw.T @ J
        b = Jw.T @ residual
        # lstsq: a degenerate direction (a single plane, a corridor) gets no update.
        x = np.linalg.lstsq(A, -b, rcond=1e-10)[0]
        omega = x[:3] / spread
        tau = x[3:]
        R_step = rotation_from_vector(omega)
        step = np.eye(4)
        step[:3, :3] = R_step
        step[:3, 3] = centre + tau - R_step @ centre
        T = step @ T
        steps += 1
        converged = (float(np.linalg.norm(omega)) < rotation_tol_rad
                     and float(np.linalg.norm(tau)) < trans_tol)
    return ICPResult(T_target_source=T, fitness=quality[0], inlier_rmse=quality[1],
                     initial_fitness=initial[0], initial_rmse=initial[1], num_iters=steps,
                     converged=converged)
