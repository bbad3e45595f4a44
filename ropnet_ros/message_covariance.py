"""SE(3) logarithm, twists and covariances of the node's output messages (ROS-free).

:func:`covariance_matrix` scales the configured variances by registration quality;
:func:`published_pose_covariance` and :func:`published_twist_covariance` express the tracker's
sensor-twist covariances as ``nav_msgs/Odometry`` wants them (the base's, not the sensor's).
:mod:`ropnet_ros.messages` re-exports the public names.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from ropnet_ros.errors import RopnetRosError
from ropnet_ros.odometry import adjoint

__all__ = [
    'MIN_QUALITY',
    'PREDICTED_INFLATION',
    'covariance_matrix',
    'published_pose_covariance',
    'published_twist_covariance',
    'se3_log',
    'twist_from_relative',
]

MIN_QUALITY = 0.01
"""Lowest fitness used when scaling a covariance (caps the scale at 1 / MIN_QUALITY)."""
PREDICTED_INFLATION = 1.0 / MIN_QUALITY
"""Factor on the configured covariances of a pose predicted by the motion prior (that of the
worst registration quality), per predicted frame in a row."""


def _check_transform(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise RopnetRosError(f'expected a finite (4, 4) transform, got shape {T.shape}')
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """SE(3) logarithm: the body twist ``(v, w)`` (6,) with ``exp([v, w]^) = T``.

    ``w`` is the rotation vector (rad), ``v`` the translational part (m).
    """
    T = _check_transform(T)
    w = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    theta = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-8:
        V_inv = np.eye(3) - 0.5 * K
    else:
        half = theta / 2
        V_inv = np.eye(3) - 0.5 * K + (1 - half / np.tan(half)) / theta**2 * (K @ K)
    return np.concatenate([V_inv @ T[:3, 3], w])


def twist_from_relative(T_prev_current: np.ndarray, dt_s: float | None) -> np.ndarray:
    """Constant body twist that moves the previous frame onto the current one in ``dt_s``.

    Args:
        T_prev_current: (4, 4) current frame -> previous frame.
        dt_s: stamp difference (s); None or <= 0 gives a zero twist.

    Returns:
        (6,) ``[vx, vy, vz, wx, wy, wz]`` in the current (child) frame, m/s and rad/s.
    """
    if dt_s is None or dt_s <= 0:
        return np.zeros(6)
    return se3_log(T_prev_current) / dt_s


def covariance_matrix(variances: np.ndarray, fitness: float | None = None) -> np.ndarray:
    """(6, 6) diagonal covariance, optionally inflated by poor registration quality.

    Args:
        variances: (6,) ``[x, y, z, roll, pitch, yaw]`` variances (m^2, rad^2), all > 0.
        fitness: registration fitness in [0, 1]; the variances are divided by
            ``fitness`` clipped to ``[MIN_QUALITY, 1]`` (a NaN fitness counts as
            ``MIN_QUALITY``: never a NaN or an over-confident covariance). None leaves them
            unscaled.
    """
    variances = np.asarray(variances, dtype=np.float64)
    if variances.shape != (6,) or not (variances > 0).all() or not np.isfinite(variances).all():
        raise RopnetRosError(f'variances must be 6 finite values > 0, got {variances.tolist()}')
    quality = MIN_QUALITY if fitness is None or math.isnan(fitness) else float(fitness)
    scale = 1.0 if fitness is None else 1.0 / min(max(quality, MIN_QUALITY), 1.0)
    return np.diag(variances * scale)


def _base_covariance(covariance: np.ndarray, T_base_sensor: np.ndarray | None) -> np.ndarray:
    """A right-twist covariance of the sensor's pose as the base's: ``Ad(X) C Ad(X)^T``."""
    if T_base_sensor is None:
        return np.array(covariance, dtype=np.float64)
    Ad = adjoint(np.asarray(T_base_sensor, dtype=np.float64))
    return Ad @ covariance @ Ad.T


def published_pose_covariance(
    covariance: np.ndarray, T_odom_base: np.ndarray, T_base_sensor: np.ndarray | None = None
) -> np.ndarray:
    """The tracker's pose covariance as ``nav_msgs/Odometry`` wants it.

    Args:
        covariance: (6, 6) covariance of ``T_odom_sensor`` in the sensor's right twist
            ``[v, w]`` (:attr:`ropnet_ros.odometry.TrackResult.pose_covariance`).
        T_odom_base: (4, 4) the published base pose.
        T_base_sensor: (4, 4) the sensor's mounting; None is the identity.

    Returns:
        (6, 6) covariance of ``[x, y, z, rot x, rot y, rot z]`` in the odometry frame's axes
        (position error and small rotation about fixed axes, m^2 / rad^2), the message's
        parametrisation: ``G Ad(X) C Ad(X)^T G^T`` with ``G = diag(R, R)``, ``R`` the base's
        rotation.
    """
    base = _base_covariance(covariance, T_base_sensor)
    G = np.zeros((6, 6))
    G[:3, :3] = G[3:, 3:] = np.asarray(T_odom_base, dtype=np.float64)[:3, :3]
    out = G @ base @ G.T
    return 0.5 * (out + out.T)


def published_twist_covariance(
    covariance: np.ndarray, dt_s: float, T_base_sensor: np.ndarray | None = None
) -> np.ndarray:
    """(6, 6) covariance of the base's body twist ``[v, w]`` (m/s, rad/s, base axes) from the
    relative pose's covariance (:attr:`~ropnet_ros.odometry.TrackResult.relative_covariance`,
    sensor right twist) over ``dt_s`` (> 0)."""
    out = _base_covariance(covariance, T_base_sensor) / float(dt_s) ** 2
    return 0.5 * (out + out.T)
