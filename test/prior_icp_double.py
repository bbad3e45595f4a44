"""A registrar double that starts ICP from the caller's ``initial`` and reports an information
matrix, so that prediction and covariance tests can run without the network."""

from __future__ import annotations

import numpy as np
from icp_double import IcpRegistrar, PreparedCloud, Registration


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
        T_start = np.eye(4) if initial is None else initial
        registration, moved, inliers = self.icp_from(source, target, T_start)
        registration.information = (
            point_to_point_information(moved[inliers]) if inliers.sum() >= 3 else np.zeros((6, 6))
        )
        return registration
