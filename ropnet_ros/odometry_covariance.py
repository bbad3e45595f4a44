"""ROS-free covariances of the tracker: a registration's relative pose and its propagation.

All are (6, 6) in the right twist ``[v (m), w (rad)]`` of the frame the pose maps from
(``T_true = T_estimated @ exp(xi)``); see :mod:`ropnet_ros.odometry`.

A registration that carries an information matrix (``information``, (6, 6), of
the left twist ``[v, w]`` of ``T_target_source`` at the target origin, as
:class:`ropnet_core.registration.Registration`) gives the covariance of the relative pose
(:func:`relative_covariance`), in the right twist of the current frame (``T_true = T_estimated @
exp(xi)``, ``xi = [v (m), w (rad)]`` in the current sensor frame)::

    covariance_scale * inlier_rmse^2 * (RESIDUAL_SCALE * inv(information) + FLOOR_RATIO^2 * D)

``RESIDUAL_SCALE`` turns the inlier RMSE, a point-to-point distance, into the point-to-plane
residual that the information matrix models (on the simulated turntable and street that
residual is 0.33 and 0.39 of the RMSE, squared 0.11 and 0.15). ``D = diag(1, 1, 1, 1/a^2, 1/a^2,
1/a^2)``, ``a`` the RMS arm of the matched points (``sqrt(tr I_ww / tr I_vv)``), is a floor:
neighbouring correspondences share their errors (the sensor's sampling pattern, normals
estimated on the voxel grid), so however many points match, a registration does not know its
translation better than ``FLOOR_RATIO * inlier_rmse`` per axis, nor its rotation better than
that at the arm. Both constants were chosen for a NEES near 6 on simulated sequences of tuning
seeds (``benchmarks/bench_nees.py``, ``docs/hardening.md``). Directions the geometry hardly
constrains still get large but finite variances (eigenvalues floored at
``MIN_INFORMATION_RATIO`` of the largest). A predicted frame's
step gets the last valid motion's covariance, scaled like the motion and inflated by
``prediction_inflation`` and by ``1 / prediction_decay`` per predicted frame in a row. The pose
covariance is accumulated along the chain, ``P_current = Ad(T^-1) P_previous Ad(T^-1)^T + C`` for
each step ``T`` of covariance ``C`` (from the reference for a registration, from the last frame
for a prediction), in the same right twist; it restarts at zero with the pose. Without an
information matrix (a registrar that has none) both are None.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ropnet_ros.odometry_motion import adjoint, rigid_inverse

__all__ = [
    'FLOOR_RATIO',
    'MIN_INFORMATION_RATIO',
    'RESIDUAL_SCALE',
    'constrained_directions',
    'propagate_covariance',
    'relative_covariance',
    'remapped_covariance',
]

MIN_INFORMATION_RATIO = 1e-9
"""Eigenvalues of an information matrix below this fraction of its largest are raised to it
before inverting: an unconstrained direction gets a large, finite variance."""
RESIDUAL_SCALE = 0.1
"""Factor on ``inlier_rmse^2 * inv(information)``: the point-to-plane residual variance that the
information models, as a fraction of the squared point-to-point RMSE."""
FLOOR_RATIO = 0.05
"""Standard deviation of the translation per axis that no number of correspondences reduces, as a
fraction of the inlier RMSE (and of the rotation, at the RMS arm)."""


def relative_covariance(
    registration: Any,
    scale: float = 1.0,
    residual_scale: float = RESIDUAL_SCALE,
    floor_ratio: float = FLOOR_RATIO,
) -> np.ndarray | None:
    """(6, 6) covariance of ``registration.T_target_source`` in the right twist of the source
    frame (``[v (m), w (rad)]``, ``T_true = T @ exp(xi)``), or None without a usable
    information matrix or residual.

    ``scale * inlier_rmse^2 * (residual_scale * inv(R) + floor_ratio^2 * D)`` with ``R =
    Ad(T)^T @ information @ Ad(T)`` (``information`` being that of the left twist at the target
    origin) and ``D = diag(1, 1, 1, 1/a^2, 1/a^2, 1/a^2)``, ``a = sqrt(tr R_ww / tr R_vv)`` (see
    the module docstring); eigenvalues of ``R`` below :data:`MIN_INFORMATION_RATIO` of the
    largest are raised to it (near-singular geometry: large, finite variances).
    ``residual_scale=1, floor_ratio=0`` is the plain ``inlier_rmse^2 * inv(R)``.
    """
    information = getattr(registration, 'information', None)
    if information is None:
        return None
    information = np.asarray(information, dtype=np.float64)
    rmse = float(getattr(registration, 'inlier_rmse', float('nan')))
    T = np.asarray(registration.T_target_source, dtype=np.float64)
    usable = information.shape == (6, 6) and np.isfinite(information).all()
    if not (usable and information.any() and np.isfinite(rmse) and rmse > 0.0):
        return None
    Ad = adjoint(T)
    right = Ad.T @ information @ Ad
    eigenvalues, vectors = np.linalg.eigh(0.5 * (right + right.T))
    if not eigenvalues[-1] > 0.0:
        return None
    eigenvalues = np.maximum(eigenvalues, MIN_INFORMATION_RATIO * eigenvalues[-1])
    covariance = float(residual_scale) * (vectors / eigenvalues) @ vectors.T
    trace_v, trace_w = np.trace(right[:3, :3]), np.trace(right[3:, 3:])
    if floor_ratio > 0.0 and trace_v > 0.0 and trace_w > 0.0:
        arm_sq = trace_w / trace_v
        covariance += float(floor_ratio) ** 2 * np.diag([1.0, 1.0, 1.0, *(3 * [1.0 / arm_sq])])
    covariance *= float(scale) * rmse**2
    return 0.5 * (covariance + covariance.T)


def propagate_covariance(
    previous: np.ndarray | None, step: np.ndarray, step_covariance: np.ndarray | None
) -> np.ndarray | None:
    """Covariance of ``T_previous @ step`` in the right twist: ``Ad(step^-1) P Ad(step^-1)^T +
    C``; None when either is unknown."""
    if previous is None or step_covariance is None:
        return None
    Ad = adjoint(rigid_inverse(step))
    out = Ad @ previous @ Ad.T + step_covariance
    return 0.5 * (out + out.T)


def constrained_directions(
    T: np.ndarray, information: np.ndarray, min_ratio: float
) -> tuple[np.ndarray, np.ndarray, int] | None:
    """The directions a degenerate registration constrains (solution remapping).

    Args:
        T: (4, 4) the registration's ``T_target_source``.
        information: (6, 6) its information matrix (left twist at the target origin).
        min_ratio: in (0, 1], the fraction of the largest eigenvalue of the scaled information
            from which an eigen-direction counts as constrained.

    Returns:
        ``(S, P, count)``: ``S`` (6, 6) diagonal scaling of the right twist, rotation as metres
        at the arm ``sqrt(tr I_ww / tr I_vv)``; ``P`` (6, 6) the projector on the constrained
        directions in the scaled twist; ``count`` of them. None when either block is empty.
    """
    Ad = adjoint(T)
    right = Ad.T @ information @ Ad
    trace_v, trace_w = np.trace(right[:3, :3]), np.trace(right[3:, 3:])
    if not (trace_v > 0.0 and trace_w > 0.0):
        return None
    arm = float(np.sqrt(trace_w / trace_v))
    S = np.diag([1.0, 1.0, 1.0, arm, arm, arm])  # y = S xi: rotation as metres at the arm
    scaled = np.linalg.inv(S) @ right @ np.linalg.inv(S)
    eigenvalues, vectors = np.linalg.eigh(0.5 * (scaled + scaled.T))
    constrained = vectors[:, eigenvalues >= min_ratio * eigenvalues[-1]]
    return S, constrained @ constrained.T, constrained.shape[1]


def remapped_covariance(
    registered: np.ndarray, prior: np.ndarray | None, S: np.ndarray, P: np.ndarray
) -> np.ndarray:
    """(6, 6) covariance of a remapped motion: the registration's along the constrained
    directions ``P``, the prior's along the others (the registration's without a prior); ``S``
    as of :func:`constrained_directions`."""
    Q = np.eye(6) - P
    registered = S @ registered @ S
    prior = registered if prior is None else S @ prior @ S
    combined = P @ registered @ P + Q @ prior @ Q
    S_inv = np.linalg.inv(S)
    return S_inv @ (0.5 * (combined + combined.T)) @ S_inv
