"""A registrar double that starts ICP from the caller's ``initial`` and reports an information
matrix, so that prediction and covariance tests can run without the network."""

from __future__ import annotations

import time

import numpy as np
from icp_double import IcpRegistrar, PreparedCloud, Registration, kabsch


def _skew(v: np.ndarray) -> np.ndarray:
    """(K, 3, 3) cross-product matrices of (K, 3) vectors."""
    out = np.zeros((v.shape[0], 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


def point_to_point_information(moved: np.ndarray) -> np.ndarray:
    """(6, 6) ``3 J^T J`` of the point-to-point residuals ``p - q`` of the (K, 3) moved
    source points, for the left twist ``[v, w]`` of ``T_target_source`` at the target origin
    (``p -> p + v + w x p``): with a residual of RMS length ``rmse`` (so ``rmse^2 / 3`` per
    axis), ``rmse^2 * inv(information)`` is the covariance of that twist."""
    J = np.concatenate([np.broadcast_to(np.eye(3), (moved.shape[0], 3, 3)), -_skew(moved)], 2)
    return 3.0 * np.einsum('kij,kil->jl', J, J)


class PriorIcpRegistrar(IcpRegistrar):
    """Point-to-point ICP (the :class:`IcpRegistrar` loop) from ``initial`` when given.

    The registration also carries ``information`` at the returned transform (see
    :func:`point_to_point_information`, over the inliers), zeros without three inliers.
    """

    def register(
        self, source: PreparedCloud, target: PreparedCloud, initial: np.ndarray | None = None
    ) -> Registration:
        self.initials.append(initial)
        start = time.perf_counter()
        T = np.eye(4) if initial is None else np.array(initial, dtype=np.float64)
        src = source.points
        for _ in range(self.iterations):
            moved = src @ T[:3, :3].T + T[:3, 3]
            dist, idx = target.tree.query(moved, distance_upper_bound=self.max_distance_m)
            keep = np.isfinite(dist)
            if keep.sum() < 3:
                break
            step = kabsch(moved[keep], target.points[idx[keep]])
            T = step @ T
            if np.linalg.norm(step[:3, 3]) < 1e-7:
                break
        moved = src @ T[:3, :3].T + T[:3, 3]
        dist, _ = target.tree.query(moved)
        inliers = dist < self.max_distance_m * 0.2
        fitness = float(inliers.mean())
        rmse = float(np.sqrt(np.mean(dist[inliers] ** 2))) if inliers.any() else float('inf')
        score = np.exp(-((dist / (self.max_distance_m * 0.2)) ** 2)).astype(np.float32)
        valid = fitness >= self.min_fitness
        registration = Registration(
            T_target_source=T,
            overlap_score=score,
            representative_idx=np.argsort(-score)[: self.num_representative],
            fitness=fitness,
            inlier_rmse=rmse,
            valid=valid,
            reason='' if valid else f'fitness {fitness:.2f} < {self.min_fitness}',
            timings_s={'icp': time.perf_counter() - start},
        )
        registration.information = (
            point_to_point_information(moved[inliers]) if inliers.sum() >= 3 else np.zeros((6, 6))
        )
        return registration
