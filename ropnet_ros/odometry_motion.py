"""ROS-free SE(3) motion of the tracker: scaling a motion, the sensor's mounting, twists.

Twists are ordered ``[v, w]`` (m, rad); ``exp([v, w]) = [R(w) | V(w) v]``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ropnet_core.deskew import se3_exp, se3_log
from ropnet_core.errors import InputError

__all__ = [
    'adjoint',
    'base_pose',
    'parse_extrinsic',
    'rigid_inverse',
    'scale_motion',
    'twist_exp',
    'twist_log',
]


def scale_motion(T: np.ndarray, factor: float) -> np.ndarray:
    """The rigid motion ``T`` extrapolated (or shortened) to ``factor`` times its duration at
    constant velocity (constant twist): ``exp(factor * log(T))``, so ``scale_motion(T, 2)`` is
    ``T @ T``.

    Args:
        T: (4, 4) rigid transform (rotation angle below pi).
        factor: >= 0.

    Returns:
        (4, 4) float64 rigid transform (identity for ``factor`` 0, ``T`` for 1).
    """
    return se3_exp(factor * se3_log(T))


def parse_extrinsic(text: str) -> np.ndarray:
    """The sensor's mounting ``T_base_sensor`` from a parameter string.

    Args:
        text: ``'x y z roll pitch yaw'`` (m, rad; ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, as
            ``static_transform_publisher``) or ``'x y z qx qy qz qw'``; spaces or commas
            between the numbers; '' (or only spaces) is the identity.

    Returns:
        (4, 4) float64 transform mapping sensor points into the base frame.

    Raises:
        InputError: not 0, 6 or 7 finite numbers, or a zero quaternion.
    """
    fields = str(text).replace(',', ' ').split()
    try:
        values = np.array([float(field) for field in fields], dtype=np.float64)
    except ValueError as err:
        raise InputError(f'sensor_to_base must be numbers, got {text!r}') from err
    T = np.eye(4)
    if values.size == 0:
        return T
    if values.size not in (6, 7) or not np.isfinite(values).all():
        raise InputError(
            f'sensor_to_base must be "x y z roll pitch yaw" or "x y z qx qy qz qw", got {text!r}'
        )
    if values.size == 6:
        T[:3, :3] = Rotation.from_euler('ZYX', values[[5, 4, 3]]).as_matrix()
    else:
        if np.linalg.norm(values[3:]) < 1e-9:
            raise InputError(f'sensor_to_base has a zero quaternion: {text!r}')
        T[:3, :3] = Rotation.from_quat(values[3:]).as_matrix()
    T[:3, 3] = values[:3]
    return T


def base_pose(T_odom_sensor: np.ndarray, T_base_sensor: np.ndarray | None) -> np.ndarray:
    """The base's pose from the sensor's: ``X @ T_odom_sensor @ X^-1`` with ``X = T_base_sensor``.

    Also maps a relative motion of the sensor (``T_prev_current``) to the base's.

    Args:
        T_odom_sensor: (4, 4) the sensor's motion since the first frame (the tracker's pose).
        T_base_sensor: (4, 4) mounting of the sensor on the base; None is the identity.

    Returns:
        (4, 4) float64 ``T_odom_base`` (the odometry frame is the base at the first frame).
    """
    T = np.asarray(T_odom_sensor, dtype=np.float64)
    if T_base_sensor is None:
        return T.copy()
    X = np.asarray(T_base_sensor, dtype=np.float64)
    X_inv = np.eye(4)
    X_inv[:3, :3] = X[:3, :3].T
    X_inv[:3, 3] = -X[:3, :3].T @ X[:3, 3]
    return X @ T @ X_inv


def adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of a rigid transform for twists ordered ``[v, w]``: ``T exp(xi) T^-1 =
    exp(adjoint(T) @ xi)``."""
    R, t = T[:3, :3], T[:3, 3]
    skew_t = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    out = np.zeros((6, 6))
    out[:3, :3], out[:3, 3:], out[3:, 3:] = R, skew_t @ R, R
    return out


twist_log = se3_log
"""(6,) twist ``[v, w]`` with ``exp([v, w]) = T`` (:func:`ropnet_core.deskew.se3_log`)."""

twist_exp = se3_exp
"""(4, 4) rigid transform ``exp([v, w])`` (:func:`ropnet_core.deskew.se3_exp`)."""


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """(4, 4) inverse of a rigid transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out
