"""ROS-free motion prediction of the frame tracker: the predicted step, the prior, deskewing.

The tracker keeps the last valid relative motion and its duration (``motion``: ``(T, dt_s)``)
and the last :data:`DESKEW_MOTIONS` of them with a positive duration; these functions turn
them into what :class:`ropnet_ros.odometry.FrameTracker` needs (see its module docstring for
the rules): the step predicted over a gap, the guess handed to the registrar, the frame's
points moved to its stamp, and the degenerate-geometry remapping of a rejected registration.

Degenerate geometry (``remap_degenerate``, off by default): a registration rejected only because
the geometry leaves some motion unconstrained (reason ``degenerate geometry...``, a corridor or a
plane) is not thrown away. Its information matrix (right twist, rotation scaled by the arm
``sqrt(tr I_ww / tr I_vv)`` so that the directions compare without units) is split into the
eigenvectors of eigenvalue at least ``degenerate_min_ratio`` of the largest, taken from the
registration, and the others, taken from the motion prior's prediction (solution remapping:
``T = T_prior @ exp(P log(T_prior^-1 T_registration))``, ``P`` the projector on the constrained
directions). The frame is OK with ``degenerate_directions`` > 0, and its covariance takes the
registration's along the constrained directions and the prediction's along the others. Before
there is a motion (the first registration after a start or reset) there is no prior: the
registration is kept as it is, with its own covariance, large along the directions it barely
constrains (the rest at zero uncertainty would fix the travel at zero for every later frame).

Deskewing (``deskew`` on, per-point times given): the points are moved to the sensor frame at
the stamp at the mean velocity of the last two valid motions
(:func:`ropnet_core.deskew.mean_motion`, :func:`ropnet_core.deskew.deskew_points`; the mean
damps the loop from one estimate to the next correction). Without a motion yet (the first
frame, after a reset) the frame is registered as measured; when the first frame is deskewed,
its reference (measured, not yet deskewed) is deskewed with the same motion and prepared again,
so that both clouds of a pair are alike.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ropnet_core.deskew import deskew_points, mean_motion
from ropnet_core.errors import InputError
from ropnet_core.registration import RIGID_TOL, rigidity_error
from ropnet_ros.odometry_covariance import (
    constrained_directions,
    relative_covariance,
    remapped_covariance,
)
from ropnet_ros.odometry_motion import adjoint, rigid_inverse, scale_motion, twist_exp, twist_log

__all__ = [
    'DESKEW_MOTIONS',
    'MAX_PRIOR_EXTRAPOLATION',
    'Motion',
    'added_prediction_covariance',
    'deskew_frame',
    'motion_prior',
    'points_for_map',
    'predicted_step',
    'remap_degenerate',
]

DESKEW_MOTIONS = 2
"""Valid motions whose mean velocity deskews a frame (see :mod:`ropnet_core.deskew`)."""
MAX_PRIOR_EXTRAPOLATION = 5.0
"""The prior extrapolates the last motion over at most this many times its duration (after
dropped frames); farther than that it is a guess no better than the network's."""

Motion = tuple[np.ndarray, float]
"""A relative motion: (4, 4) ``T_previous_current`` and the seconds it took."""


def predicted_step(
    motion: Motion | None,
    motion_covariance: np.ndarray | None,
    dt_frame_ns: int,
    predicted_in_row: int,
    prediction_decay: float,
    prediction_inflation: float,
    with_covariance: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The predicted motion from the last frame to one ``dt_frame_ns`` later and its
    covariance (when asked and known).

    The last valid motion at constant velocity, decayed by ``prediction_decay`` per predicted
    frame in a row; rest without a motion or time. The covariance is the last motion's (times
    the square of the extrapolation beyond one motion), times ``prediction_inflation`` and
    ``1 / prediction_decay`` per predicted frame in a row before this one (zero at rest).

    Returns:
        (4, 4) step and its (6, 6) covariance (right twist of the new frame), or None.
    """
    if motion is None or dt_frame_ns <= 0:
        return np.eye(4), np.zeros((6, 6)) if with_covariance else None
    T_last, dt_last = motion
    # Without a time base (the last motion had equal stamps) it is taken as one frame's.
    scale = 1.0 if dt_last <= 0.0 else min(dt_frame_ns / 1e9 / dt_last, MAX_PRIOR_EXTRAPOLATION)
    decay = float(prediction_decay) ** predicted_in_row
    step = scale_motion(T_last, scale * decay)
    covariance = None
    if with_covariance and motion_covariance is not None:
        doubt = max(float(prediction_decay), 1e-3) ** -predicted_in_row
        inflation = float(prediction_inflation) * doubt
        covariance = inflation * max(scale, 1.0) ** 2 * motion_covariance
    return step, covariance


def motion_prior(motion: Motion | None, dt_s: float) -> np.ndarray | None:
    """The constant-velocity guess of ``T_reference_current`` ``dt_s`` (s) after the reference:
    the last motion scaled to it (at most :data:`MAX_PRIOR_EXTRAPOLATION` times), the last
    motion itself without a time base, None without a motion."""
    if motion is None:
        return None
    T_last, dt_last = motion
    if dt_last <= 0.0 or dt_s <= 0.0:
        # Equal stamps: no time base to scale by; the last motion is the best guess.
        return T_last.copy()
    return scale_motion(T_last, min(dt_s / dt_last, MAX_PRIOR_EXTRAPOLATION))


def deskew_frame(
    points: np.ndarray, times_s: np.ndarray, deskew_motions: list[Motion]
) -> tuple[np.ndarray, bool, str]:
    """The points moved to the stamp at the mean velocity of ``deskew_motions``.

    Args:
        points: (N, 3) or (N, 6) the measured frame (m).
        times_s: (N,) each point's time after the stamp (s).
        deskew_motions: the last valid motions with a positive duration (the newest last).

    Returns:
        The points (deskewed, or as given), whether they were deskewed, and why not ('' when
        they were).
    """
    if not deskew_motions:
        return points, False, 'no time base for the motion (equal stamps)'
    dt_s = deskew_motions[-1][1]
    try:
        motion = mean_motion(deskew_motions, dt_s)
        return deskew_points(points, times_s, motion, dt_s), True, ''
    except InputError as err:
        return points, False, str(err)


def remap_degenerate(
    registration: Any,
    T_prior: np.ndarray | None,
    prior_covariance: np.ndarray | None,
    min_ratio: float,
    covariance_scale: float,
) -> tuple[np.ndarray, np.ndarray | None, int] | None:
    """A registration rejected for degenerate geometry, its unconstrained directions taken
    from the prior (solution remapping; see the module docstring).

    Args:
        registration: has ``T_target_source`` (4, 4) and ``information`` (6, 6).
        T_prior: (4, 4) the predicted ``T_reference_current``; None without a motion yet (the
            first registration after a start or reset), when the registration is kept in
            every direction: nothing knows the unconstrained ones better, and its covariance
            says how little it does.
        prior_covariance: (6, 6) its covariance, or None.
        min_ratio: ``degenerate_min_ratio``.
        covariance_scale: as :func:`ropnet_ros.odometry_covariance.relative_covariance`'s.

    Returns:
        ``(T_reference_current, covariance, unconstrained directions)``, or None when the
        registration has no usable rigid estimate or information matrix.
    """
    T_est = np.asarray(registration.T_target_source, dtype=np.float64)
    information = np.asarray(getattr(registration, 'information', np.zeros((6, 6))))
    if rigidity_error(T_est) > RIGID_TOL or information.shape != (6, 6):
        return None
    if not (np.isfinite(information).all() and information.any()):
        return None
    split = constrained_directions(T_est, information, min_ratio)
    if split is None:
        return None
    S, P, num_constrained = split
    if T_prior is None:
        return T_est, relative_covariance(registration, covariance_scale), 6 - num_constrained
    difference = S @ twist_log(rigid_inverse(T_prior) @ T_est)
    T = T_prior @ twist_exp(np.linalg.solve(S, P @ difference))
    covariance = relative_covariance(registration, covariance_scale)
    if covariance is not None:
        covariance = remapped_covariance(covariance, prior_covariance, S, P)
    return T, covariance, 6 - num_constrained


def added_prediction_covariance(
    pose_covariance: np.ndarray | None,
    reference_covariance: np.ndarray | None,
    T_reference_last: np.ndarray,
    step: np.ndarray,
    step_covariance: np.ndarray,
) -> np.ndarray:
    """After predicted frames the prior is relative to the reference: what the predictions
    added to the pose since it, carried through this ``step`` (``step_covariance`` when the
    pose's covariance is unknown).

    Args:
        pose_covariance: (6, 6) of the last frame's pose, or None.
        reference_covariance: (6, 6) of the reference's pose, or None.
        T_reference_last: (4, 4) the last frame's pose relative to the reference.
        step: (4, 4) the predicted step from the last frame.
        step_covariance: (6, 6) its covariance.
    """
    if pose_covariance is None or reference_covariance is None:
        return step_covariance
    Ad_r = adjoint(rigid_inverse(T_reference_last))
    Ad_s = adjoint(rigid_inverse(step))
    added = pose_covariance - Ad_r @ reference_covariance @ Ad_r.T
    return Ad_s @ added @ Ad_s.T + step_covariance


def points_for_map(
    points: np.ndarray,
    skew: tuple[np.ndarray, np.ndarray] | None,
    motions: list[Motion],
) -> tuple[np.ndarray, bool]:
    """The points an accepted frame adds to the local map, and whether they are still skewed.

    A frame measured before any motion was known (start-up, reset: ``skew`` holds its measured
    points and times) is deskewed with ``motions``, which then hold the motion its own
    registration found, so that the map holds a deskewed sweep from the next frame on.

    Args:
        points: (N, 3|6) the frame as registered.
        skew: ``(measured points, per-point times (s))`` of a frame that was not deskewed, or
            None.
        motions: the tracker's last motions for deskewing (``(T, dt_s)``).
    """
    if skew is None:
        return points, False
    if not motions:
        return points, True
    deskewed_points, deskewed, _ = deskew_frame(skew[0], skew[1], motions)
    return (deskewed_points, False) if deskewed else (points, True)
