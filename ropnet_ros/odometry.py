"""ROS-free frame-to-frame tracker shared by ``register_node`` and bag replay.

Each frame is registered as the source to the previous frame as the target, and the relative
motions are chained into an odometry pose::

    T_odom_current = T_odom_prev @ T_prev_current

Rules:
    * The first frame (and the first frame after a reset) becomes the reference; its pose is
      the current odometry pose (identity at start).
    * A frame's prepared cloud is computed once and reused when the frame becomes the target.
    * A valid registration of the current frame onto the reference gives its pose from the
      reference's: ``T_odom_current = T_odom_reference @ T_reference_current``; the current
      frame becomes the reference.
    * An invalid registration (a registrar that raises other than ``InputError`` gives one,
      with the exception as the reason) does not freeze the trajectory: with
      ``predict_on_invalid`` (the default) the pose is predicted with the motion prior and the
      frame is PREDICTED. The prediction moves the last frame's pose, valid or predicted, by
      the last valid relative motion at constant velocity, scaled to the time since the last
      frame and by ``prediction_decay ** m`` after ``m`` predicted frames in a row (full speed
      for the first, then decaying towards rest); with no motion known yet (after the first
      frame or a reset) the prediction is rest. The last good frame stays the reference, and
      the next registration starts from the predicted pose: the registrar is given
      ``initial = T_reference_current`` predicted (whatever ``motion_prior``). Without
      ``predict_on_invalid`` the frame is INVALID and the pose stays where it was.
    * After ``max_invalid_in_row`` invalid registrations in a row the current frame becomes
      the reference at its pose (predicted, or held); the motion prior and its decay are kept,
      so the prediction goes on if the new reference is bad too.
    * A stamp earlier than the previous one (a bag looping) resets the tracker: the motion
      prior and the count of predicted frames are forgotten; the pose then restarts at
      identity or continues, by ``restart_pose_on_reset``. Equal stamps predict no motion.
    * An ``InputError`` (a cloud the registrar refuses) leaves no trace: the next frame is
      predicted or registered over the longer time since the last frame tracked.
    * With ``motion_prior='constant_velocity'`` (off by default) the last relative motion, scaled
      to the time since the reference frame, is handed to the registrar as ``initial``: a
      guess it refines from when that fits better than the network's estimate. A reset forgets
      it.
    * With ``deskew`` on and per-point times given, the points are first moved to the sensor
      frame at the stamp at the mean velocity of the last two valid motions
      (:func:`ropnet_core.deskew.mean_motion`, :func:`ropnet_core.deskew.deskew_points`; the
      mean damps the loop from one estimate to the next correction); the pose then refers to
      the stamp. Without a
      motion yet (the first frame, after a reset) the frame is registered as measured; when
      the first frame is deskewed, its reference (measured, not yet deskewed) is deskewed with
      the same motion and prepared again, so that both clouds of a pair are alike.

Covariances: a registration that carries an information matrix (``information``, (6, 6), of
the left twist ``[v, w]`` of ``T_target_source`` at the target origin, as
:class:`ropnet_core.registration.Registration`) gives the covariance of the relative pose,
``covariance_scale * inlier_rmse^2 * inv(information)`` moved to the right twist of the current
frame (``T_true = T_estimated @ exp(xi)``, ``xi = [v (m), w (rad)]`` in the current sensor frame;
:func:`relative_covariance`). Directions the geometry hardly constrains get large but finite
variances (eigenvalues floored at ``MIN_INFORMATION_RATIO`` of the largest). A predicted frame's
step gets the last valid motion's covariance, scaled like the motion and inflated by
``prediction_inflation`` and by ``1 / prediction_decay`` per predicted frame in a row. The pose
covariance is accumulated along the chain, ``P_current = Ad(T^-1) P_previous Ad(T^-1)^T + C`` for
each step ``T`` of covariance ``C`` (from the reference for a registration, from the last frame
for a prediction), in the same right twist; it restarts at zero with the pose. Without an
information matrix (a registrar that has none) both are None.

Degenerate geometry (``remap_degenerate``, off by default): a registration rejected only because
the geometry leaves some motion unconstrained (reason ``degenerate geometry...``, a corridor or a
plane) is not thrown away. Its information matrix (right twist, rotation scaled by the arm
``sqrt(tr I_ww / tr I_vv)`` so that the directions compare without units) is split into the
eigenvectors of eigenvalue at least ``degenerate_min_ratio`` of the largest, taken from the
registration, and the others, taken from the motion prior's prediction (solution remapping:
``T = T_prior @ exp(P log(T_prior^-1 T_registration))``, ``P`` the projector on the constrained
directions). The frame is OK with ``degenerate_directions`` > 0, and its covariance takes the
registration's along the constrained directions and the prediction's along the others.

Frames (REP-105): the tracker works in the sensor (cloud) frame. With the sensor rigidly
mounted at ``X = T_base_sensor`` and the odometry frame on the base at the first frame, the base
pose is ``T_odom_base = X @ T_odom_sensor @ X^-1`` (:func:`base_pose`), where ``T_odom_sensor``
is the tracker's pose (the sensor's motion since the first frame).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from ropnet_core.deskew import deskew_points, mean_motion
from ropnet_core.errors import InputError, RegistrationError
from ropnet_core.registration import RIGID_TOL, rigidity_error

__all__ = [
    'MOTION_PRIORS',
    'FrameTracker',
    'RegistrarLike',
    'RegistrationLike',
    'TrackResult',
    'TrackStatus',
    'TrackerConfig',
    'adjoint',
    'base_pose',
    'parse_extrinsic',
    'propagate_covariance',
    'relative_covariance',
    'scale_motion',
]


class RegistrationLike(Protocol):
    """What the tracker reads from a registration result (``ropnet_core.registrar``'s)."""

    T_target_source: np.ndarray
    """(4, 4) float64 mapping source points into the target frame."""
    valid: bool
    reason: str
    fitness: float
    inlier_rmse: float
    overlap_score: np.ndarray
    """(N_input,) float32 in [0, 1] over the source cloud given to ``prepare``."""
    representative_idx: np.ndarray
    """(K,) indices into the source cloud of the points the network kept."""
    timings_s: dict[str, float]


class RegistrarLike(Protocol):
    """A pluggable registrar: ``ropnet_core.registrar.Registrar`` or a test double."""

    def prepare(self, cloud: np.ndarray) -> Any:
        """Preprocess one cloud ``(N, 3)`` or ``(N, 6)`` so that it can be reused."""
        ...

    def register(
        self, source: Any, target: Any, initial: np.ndarray | None = None
    ) -> RegistrationLike:
        """Register ``source`` onto ``target`` (both prepared); ``initial`` is an optional
        (4, 4) guess of ``T_target_source``."""
        ...


MOTION_PRIORS = ('constant_velocity', 'none')
DESKEW_MOTIONS = 2
"""Valid motions whose mean velocity deskews a frame (see :mod:`ropnet_core.deskew`)."""
MIN_INFORMATION_RATIO = 1e-9
"""Eigenvalues of an information matrix below this fraction of its largest are raised to it
before inverting: an unconstrained direction gets a large, finite variance."""
MAX_PRIOR_EXTRAPOLATION = 5.0
"""The prior extrapolates the last motion over at most this many times its duration (after
dropped frames); farther than that it is a guess no better than the network's."""


def _left_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """(3, 3) ``V`` of the SE(3) exponential: ``exp([w, u]) = [R(w) | V(w) u]``."""
    theta = float(np.linalg.norm(rotvec))
    K = np.array(
        [[0.0, -rotvec[2], rotvec[1]], [rotvec[2], 0.0, -rotvec[0]], [-rotvec[1], rotvec[0], 0.0]]
    )
    if theta < 1e-6:  # series: 1/2 - theta^2/24 and 1/6 - theta^2/120
        a, b = 0.5 - theta**2 / 24.0, 1.0 / 6.0 - theta**2 / 120.0
    else:
        a, b = (1.0 - np.cos(theta)) / theta**2, (theta - np.sin(theta)) / theta**3
    return np.eye(3) + a * K + b * (K @ K)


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
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    twist_t = np.linalg.solve(_left_jacobian(rotvec), np.asarray(T[:3, 3], dtype=np.float64))
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(factor * rotvec).as_matrix()
    out[:3, 3] = _left_jacobian(factor * rotvec) @ (factor * twist_t)
    return out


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


def relative_covariance(registration: Any, scale: float = 1.0) -> np.ndarray | None:
    """(6, 6) covariance of ``registration.T_target_source`` in the right twist of the source
    frame (``[v (m), w (rad)]``, ``T_true = T @ exp(xi)``), or None without a usable
    information matrix or residual.

    ``scale * inlier_rmse^2 * inv(Ad(T)^T @ information @ Ad(T))``, ``information`` being that of
    the left twist at the target origin; eigenvalues below :data:`MIN_INFORMATION_RATIO` of the
    largest are raised to it (near-singular geometry: large, finite variances).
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
    covariance = float(scale) * rmse**2 * (vectors / eigenvalues) @ vectors.T
    return 0.5 * (covariance + covariance.T)


def propagate_covariance(
    previous: np.ndarray | None, step: np.ndarray, step_covariance: np.ndarray | None
) -> np.ndarray | None:
    """Covariance of ``T_previous @ step`` in the right twist: ``Ad(step^-1) P Ad(step^-1)^T +
    C``; None when either is unknown."""
    if previous is None or step_covariance is None:
        return None
    Ad = adjoint(_inverse(step))
    out = Ad @ previous @ Ad.T + step_covariance
    return 0.5 * (out + out.T)


def _log(T: np.ndarray) -> np.ndarray:
    """(6,) twist ``[v, w]`` with ``exp([v, w]) = T`` (rotation angle below pi)."""
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return np.concatenate([np.linalg.solve(_left_jacobian(rotvec), T[:3, 3]), rotvec])


def _exp(xi: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform ``exp([v, w])``."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(xi[3:]).as_matrix()
    out[:3, 3] = _left_jacobian(xi[3:]) @ xi[:3]
    return out


def _copy(matrix: np.ndarray | None) -> np.ndarray | None:
    return None if matrix is None else matrix.copy()


def _inverse(T: np.ndarray) -> np.ndarray:
    """(4, 4) inverse of a rigid transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


class TrackStatus(str, enum.Enum):
    """What happened to a frame."""

    FIRST = 'first'
    """First frame: became the reference, pose unchanged (identity at start)."""
    OK = 'ok'
    """Registered; the pose moved by the relative transform."""
    INVALID = 'invalid'
    """Registration invalid, prediction off: pose unchanged."""
    PREDICTED = 'predicted'
    """Registration invalid: the pose was predicted with the motion prior (constant velocity,
    decaying); the last good frame stays the reference."""
    RESET = 'reset'
    """Reset (requested or stamp went backwards): became the reference."""


@dataclass(frozen=True)
class TrackerConfig:
    """Behaviour of :class:`FrameTracker`.

    Attributes:
        max_invalid_in_row: invalid registrations in a row after which the current frame becomes
            the reference (the pose continues).
        restart_pose_on_reset: on a reset (requested or backwards stamp) restart the pose at
            identity instead of continuing from the last pose.
        motion_prior: ``'constant_velocity'``: offer the registrar the last relative motion,
            scaled to the elapsed time, as its initial guess; ``'none'``: no guess.
        deskew: correct frames given with per-point times to their stamp with the last
            relative motion (constant velocity).
        predict_on_invalid: on an invalid registration predict the pose with the motion prior
            (PREDICTED) instead of holding it (INVALID).
        prediction_decay: in [0, 1], the factor on the predicted velocity per predicted frame
            in a row (1: constant velocity for ever, 0: rest after the first).
        covariance_scale: factor on ``inlier_rmse^2 * inv(information)`` (a calibration of the
            residual's variance; see the module docstring).
        prediction_inflation: factor (>= 1) on the last valid motion's covariance for a
            predicted step.
        remap_degenerate: keep the constrained directions of a registration rejected for
            degenerate geometry and take the others from the motion prior (module docstring).
        degenerate_min_ratio: in (0, 1], an eigen-direction of the (scaled) information with
            at least this fraction of the largest eigenvalue counts as constrained.
    """

    max_invalid_in_row: int = 5
    restart_pose_on_reset: bool = False
    motion_prior: str = 'none'
    deskew: bool = False
    predict_on_invalid: bool = True
    prediction_decay: float = 0.5
    covariance_scale: float = 1.0
    prediction_inflation: float = 10.0
    remap_degenerate: bool = False
    degenerate_min_ratio: float = 0.02

    def __post_init__(self) -> None:
        if int(self.max_invalid_in_row) < 1:
            raise InputError(f'max_invalid_in_row must be >= 1, got {self.max_invalid_in_row}')
        if self.motion_prior not in MOTION_PRIORS:
            raise InputError(
                f'motion_prior must be one of {MOTION_PRIORS}, got {self.motion_prior!r}'
            )
        if not 0.0 <= float(self.prediction_decay) <= 1.0:
            raise InputError(f'prediction_decay must be in [0, 1], got {self.prediction_decay}')
        if not float(self.covariance_scale) > 0.0 or not np.isfinite(self.covariance_scale):
            raise InputError(f'covariance_scale must be > 0, got {self.covariance_scale}')
        if not 1.0 <= float(self.prediction_inflation) < float('inf'):
            raise InputError(f'prediction_inflation must be >= 1, got {self.prediction_inflation}')


@dataclass(frozen=True)
class TrackResult:
    """Outcome of one frame.

    Attributes:
        T_odom_current: (4, 4) float64 pose of the current frame in the odometry frame.
        T_prev_current: (4, 4) float64 current frame -> reference frame: registered (OK) or
            predicted (PREDICTED); identity otherwise.
        registration: the registrar's result; None for FIRST and RESET frames.
        stamp_ns: the frame's stamp (ns).
        status: see :class:`TrackStatus`.
        dt_s: stamp difference to the reference frame (s); None for FIRST and RESET frames.
        reinitialised: the frame became the reference after too many invalid registrations.
        reason: why a frame is INVALID, PREDICTED or RESET ('' otherwise).
        deskewed: the points were corrected to the stamp before registration.
        points: (N, 3) or (N, 6) the points given to the registrar (deskewed when
            ``deskewed``), in the sensor frame at the stamp; None when not kept.
        deskew_error: why per-point times were given but not used ('' otherwise).
        predicted_in_row: PREDICTED frames in a row up to this one (0 unless PREDICTED).
        relative_covariance: (6, 6) covariance of ``T_prev_current`` (OK: the registration's,
            PREDICTED: the prediction's) in the right twist ``[v (m), w (rad)]`` of the current
            sensor frame; None when unknown (FIRST, RESET, INVALID, no information matrix).
        pose_covariance: (6, 6) covariance of ``T_odom_current`` in the same twist, accumulated
            since the pose last restarted; None when unknown.
        degenerate_directions: of an OK frame, how many of the six directions came from the
            motion prior because the geometry left them unconstrained (``remap_degenerate``).
    """

    T_odom_current: np.ndarray
    T_prev_current: np.ndarray
    registration: RegistrationLike | None
    stamp_ns: int
    status: TrackStatus
    dt_s: float | None = None
    reinitialised: bool = False
    reason: str = ''
    deskewed: bool = False
    points: np.ndarray | None = None
    deskew_error: str = ''
    predicted_in_row: int = 0
    relative_covariance: np.ndarray | None = None
    pose_covariance: np.ndarray | None = None
    degenerate_directions: int = 0


class FrameTracker:
    """Chains frame-to-frame registrations into odometry (see the module docstring).

    Args:
        registrar: object with ``prepare`` and ``register`` (:class:`RegistrarLike`).
        config: tracker behaviour.
    """

    def __init__(self, registrar: RegistrarLike, config: TrackerConfig | None = None) -> None:
        self.registrar = registrar
        self.config = config or TrackerConfig()
        self._T_odom = np.eye(4)
        self._reference: Any = None
        self._reference_stamp_ns: int | None = None
        self._last_stamp_ns: int | None = None
        self._pending_reset: bool | None = None
        self.num_frames = 0
        self.num_invalid = 0
        self.num_invalid_in_row = 0
        self.num_resets = 0
        self.num_reinitialisations = 0
        self.num_deskewed = 0
        self.num_predicted = 0
        """Frames whose pose was predicted (PREDICTED), since the start."""
        self.num_predicted_in_row = 0
        """PREDICTED frames since the last valid registration (or reset)."""
        self.num_degenerate = 0
        """OK frames whose unconstrained directions came from the motion prior."""
        self._pose_covariance: np.ndarray | None = np.zeros((6, 6))
        """Covariance of the current pose (right twist); None once a step had none."""
        self._reference_covariance: np.ndarray | None = np.zeros((6, 6))
        """Covariance of the reference frame's pose."""
        self._motion_covariance: np.ndarray | None = None
        """Covariance of the last valid relative motion (the prior's)."""
        self._T_odom_reference = np.eye(4)
        """Pose of the reference frame (the last good one; it differs from the current pose
        after predicted frames)."""
        self._motion: tuple[np.ndarray, float] | None = None
        """The last valid relative motion and the seconds it took (the motion prior)."""
        self._deskew_motions: list[tuple[np.ndarray, float]] = []
        """The last valid motions with a positive duration (deskewing)."""
        self._reference_skew: tuple[np.ndarray, np.ndarray] | None = None
        """Points and point times of a reference taken as measured although it had times."""

    @property
    def T_odom_current(self) -> np.ndarray:
        """(4, 4) pose of the last frame in the odometry frame (a copy)."""
        return self._T_odom.copy()

    @property
    def has_reference(self) -> bool:
        """True once a frame is held as the reference."""
        return self._reference is not None

    def reset(self, restart_pose: bool | None = None) -> None:
        """Make the next frame the new reference.

        Args:
            restart_pose: restart the pose at identity; None uses
                ``config.restart_pose_on_reset``.
        """
        self._pending_reset = (
            self.config.restart_pose_on_reset if restart_pose is None else bool(restart_pose)
        )

    def process(
        self, points: np.ndarray, stamp_ns: int, point_times_s: np.ndarray | None = None
    ) -> TrackResult:
        """Track one frame.

        Args:
            points: (N, 3) xyz or (N, 6) xyz + normals of the current frame (m).
            stamp_ns: the frame's stamp (ns).
            point_times_s: (N,) time of each point after the stamp (s), for deskewing (used
                when ``config.deskew``); None: the frame has no per-point times.

        Returns:
            :class:`TrackResult`.

        Raises:
            InputError: the registrar cannot prepare (or register) the cloud, e.g. too few
                points; the tracker's state is unchanged. Any other exception of the
                registrar's ``register`` (a bug, a CUDA error) is an INVALID frame instead.
        """
        stamp_ns = int(stamp_ns)
        measured = points
        points, deskewed, deskew_error = self._deskew(points, stamp_ns, point_times_s)
        prepared = self.registrar.prepare(points)
        self.num_frames += 1
        self.num_deskewed += deskewed
        extra = {'deskewed': deskewed, 'points': points, 'deskew_error': deskew_error}
        skew = (
            (measured, point_times_s)
            if point_times_s is not None and self.config.deskew and not deskewed
            else None
        )

        # Resets: requested, or time went backwards (a bag looping).
        reset_reason = ''
        restart_pose = self.config.restart_pose_on_reset
        if self._pending_reset is not None and self._reference is not None:
            reset_reason, restart_pose = 'reset requested', self._pending_reset
        elif self._last_stamp_ns is not None and stamp_ns < self._last_stamp_ns:
            reset_reason = (
                f'stamp went backwards by {(self._last_stamp_ns - stamp_ns) / 1e9:.3f} s'
            )
        self._pending_reset = None
        if self._reference is None or reset_reason:
            if reset_reason:
                self.num_resets += 1
                if restart_pose:
                    self._T_odom = np.eye(4)
                    self._pose_covariance = np.zeros((6, 6))
            self._take_reference(prepared, stamp_ns)
            self._reference_skew = skew
            return TrackResult(
                T_odom_current=self._T_odom.copy(),
                T_prev_current=np.eye(4),
                registration=None,
                stamp_ns=stamp_ns,
                status=TrackStatus.RESET if reset_reason else TrackStatus.FIRST,
                reason=reset_reason,
                pose_covariance=_copy(self._pose_covariance),
                **extra,
            )

        # Register current (source) onto the reference (target).
        dt_s = (stamp_ns - self._reference_stamp_ns) / 1e9
        last_stamp_ns, self._last_stamp_ns = self._last_stamp_ns, stamp_ns
        prior = self._prior(dt_s, stamp_ns - last_stamp_ns)
        if deskewed and self._reference_skew is not None:
            self._deskew_reference()
        try:
            # Without a prior, the two-argument call: registrars written before ``initial``
            # existed keep working while the prior is off (the default).
            if prior is None:
                registration = self.registrar.register(prepared, self._reference)
            else:
                registration = self.registrar.register(prepared, self._reference, initial=prior)
            valid = bool(registration.valid)
            reason = '' if valid else (str(registration.reason) or 'invalid')
            if valid and rigidity_error(registration.T_target_source) > RIGID_TOL:
                valid, reason = False, 'transform is not a finite rigid motion'
        except InputError:
            # The cloud is refused, as by prepare: leave no trace of this frame.
            self.num_frames -= 1
            self.num_deskewed -= deskewed
            self._last_stamp_ns = last_stamp_ns
            raise
        except RegistrationError as err:
            registration, valid, reason = None, False, str(err)
        except Exception as err:  # noqa: BLE001 (a registrar bug must not move or stop odometry)
            registration, valid = None, False
            reason = f'registrar failed: {type(err).__name__}: {err}'

        remapped = None
        if not valid and self.config.remap_degenerate and reason.startswith('degenerate geometry'):
            remapped = self._remap(registration, stamp_ns - last_stamp_ns)
            valid = remapped is not None
        if valid:
            T_prev_current = np.asarray(registration.T_target_source, dtype=np.float64)
            degenerate_directions = 0
            if remapped is not None:
                T_prev_current, covariance, degenerate_directions = remapped
                self.num_degenerate += 1
            else:
                covariance = relative_covariance(registration, self.config.covariance_scale)
            self._T_odom = self._T_odom_reference @ T_prev_current
            self._T_odom_reference = self._T_odom.copy()
            self.num_predicted_in_row = 0
            self._motion_covariance = covariance
            self._pose_covariance = propagate_covariance(
                self._reference_covariance, T_prev_current, covariance
            )
            self._reference_covariance = _copy(self._pose_covariance)
            self._motion = (T_prev_current.copy(), dt_s)
            if dt_s > 0.0:
                self._deskew_motions = [*self._deskew_motions, (T_prev_current.copy(), dt_s)][
                    -DESKEW_MOTIONS:
                ]
            self.num_invalid_in_row = 0
            self._reference, self._reference_stamp_ns = prepared, stamp_ns
            self._reference_skew = skew
            return TrackResult(
                T_odom_current=self._T_odom.copy(),
                T_prev_current=T_prev_current.copy(),
                registration=registration,
                stamp_ns=stamp_ns,
                status=TrackStatus.OK,
                dt_s=dt_s,
                relative_covariance=_copy(covariance),
                pose_covariance=_copy(self._pose_covariance),
                degenerate_directions=degenerate_directions,
                **extra,
            )

        # Invalid: the pose is predicted (or held); the last good frame stays the reference
        # unless too many fail.
        self.num_invalid += 1
        self.num_invalid_in_row += 1
        predicted = self.config.predict_on_invalid
        T_reference_current = np.eye(4)
        covariance = None
        if predicted:
            step, step_covariance = self._predicted_step(stamp_ns - last_stamp_ns, True)
            self._T_odom = self._T_odom @ step
            T_reference_current = _inverse(self._T_odom_reference) @ self._T_odom
            self._pose_covariance = propagate_covariance(
                self._pose_covariance, step, step_covariance
            )
            # The prediction's covariance from the reference: that of the pose, less the
            # reference's (both in the current frame).
            if self._pose_covariance is not None and self._reference_covariance is not None:
                Ad = adjoint(_inverse(T_reference_current))
                covariance = self._pose_covariance - Ad @ self._reference_covariance @ Ad.T
            self.num_predicted += 1
            self.num_predicted_in_row += 1
        reinitialised = self.num_invalid_in_row >= self.config.max_invalid_in_row
        if reinitialised:
            self.num_reinitialisations += 1
            self._take_reference(prepared, stamp_ns, keep_motion=True)
            self._reference_skew = skew
        return TrackResult(
            T_odom_current=self._T_odom.copy(),
            T_prev_current=T_reference_current,
            registration=registration,
            stamp_ns=stamp_ns,
            status=TrackStatus.PREDICTED if predicted else TrackStatus.INVALID,
            dt_s=dt_s,
            reinitialised=reinitialised,
            reason=reason,
            predicted_in_row=self.num_predicted_in_row if predicted else 0,
            relative_covariance=covariance,
            pose_covariance=_copy(self._pose_covariance) if predicted else None,
            **extra,
        )

    def _prior(self, dt_s: float, dt_frame_ns: int) -> np.ndarray | None:
        """The guess of ``T_reference_current`` handed to the registrar, or None.

        After predicted frames: the predicted pose of the current frame relative to the kept
        reference. Otherwise, with ``motion_prior='constant_velocity'``, the last motion scaled
        to ``dt_s`` (s since the reference); None without a prior or a motion yet.
        """
        if self.num_predicted_in_row > 0:
            T_predicted = self._T_odom @ self._predicted_step(dt_frame_ns)[0]
            return _inverse(self._T_odom_reference) @ T_predicted
        if self.config.motion_prior == 'none' or self._motion is None:
            return None
        T_last, dt_last = self._motion
        if dt_last <= 0.0 or dt_s <= 0.0:
            # Equal stamps: no time base to scale by; the last motion is the best guess.
            return T_last.copy()
        return scale_motion(T_last, min(dt_s / dt_last, MAX_PRIOR_EXTRAPOLATION))

    def _remap(
        self, registration: Any, dt_frame_ns: int
    ) -> tuple[np.ndarray, np.ndarray | None, int] | None:
        """``(T_reference_current, covariance, directions from the prior)`` of a registration
        rejected for degenerate geometry (see the module docstring), or None when it has no
        usable rigid estimate or information matrix."""
        T_est = np.asarray(registration.T_target_source, dtype=np.float64)
        information = np.asarray(getattr(registration, 'information', np.zeros((6, 6))))
        if rigidity_error(T_est) > RIGID_TOL or information.shape != (6, 6):
            return None
        if not (np.isfinite(information).all() and information.any()):
            return None
        step, step_covariance = self._predicted_step(dt_frame_ns, True)
        T_prior = _inverse(self._T_odom_reference) @ self._T_odom @ step
        Ad = adjoint(T_est)
        right = Ad.T @ information @ Ad
        trace_v, trace_w = np.trace(right[:3, :3]), np.trace(right[3:, 3:])
        if not (trace_v > 0.0 and trace_w > 0.0):
            return None
        arm = float(np.sqrt(trace_w / trace_v))
        S = np.diag([1.0, 1.0, 1.0, arm, arm, arm])  # y = S xi: rotation as metres at the arm
        scaled = np.linalg.inv(S) @ right @ np.linalg.inv(S)
        eigenvalues, vectors = np.linalg.eigh(0.5 * (scaled + scaled.T))
        constrained = vectors[:, eigenvalues >= self.config.degenerate_min_ratio * eigenvalues[-1]]
        P = constrained @ constrained.T
        difference = S @ _log(_inverse(T_prior) @ T_est)
        T = T_prior @ _exp(np.linalg.solve(S, P @ difference))
        covariance = relative_covariance(registration, self.config.covariance_scale)
        if covariance is not None:
            Q = np.eye(6) - P
            registered = S @ covariance @ S
            prior_covariance = step_covariance
            if self.num_predicted_in_row > 0 and step_covariance is not None:
                # After predicted frames the prior is relative to the reference: what the
                # predictions added to the pose since it, carried through this step.
                pose, reference = self._pose_covariance, self._reference_covariance
                if pose is not None and reference is not None:
                    Ad_r = adjoint(_inverse(_inverse(self._T_odom_reference) @ self._T_odom))
                    Ad_s = adjoint(_inverse(step))
                    added = pose - Ad_r @ reference @ Ad_r.T
                    prior_covariance = Ad_s @ added @ Ad_s.T + step_covariance
            prior = registered if prior_covariance is None else S @ prior_covariance @ S
            combined = P @ registered @ P + Q @ prior @ Q
            S_inv = np.linalg.inv(S)
            covariance = S_inv @ (0.5 * (combined + combined.T)) @ S_inv
        return T, covariance, 6 - constrained.shape[1]

    def _predicted_step(
        self, dt_frame_ns: int, with_covariance: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The predicted motion from the last frame to one ``dt_frame_ns`` later and its
        covariance (when asked and known).

        The last valid motion at constant velocity, decayed by ``prediction_decay`` per predicted
        frame in a row; rest without a motion or time. The covariance is the last motion's (times
        the square of the extrapolation beyond one motion), times ``prediction_inflation`` and
        ``1 / prediction_decay`` per predicted frame in a row before this one (zero at rest).
        """
        if self._motion is None or dt_frame_ns <= 0:
            return np.eye(4), np.zeros((6, 6)) if with_covariance else None
        T_last, dt_last = self._motion
        # Without a time base (the last motion had equal stamps) it is taken as one frame's.
        scale = (
            1.0 if dt_last <= 0.0 else min(dt_frame_ns / 1e9 / dt_last, MAX_PRIOR_EXTRAPOLATION)
        )
        decay = float(self.config.prediction_decay) ** self.num_predicted_in_row
        step = scale_motion(T_last, scale * decay)
        covariance = None
        if with_covariance and self._motion_covariance is not None:
            doubt = max(float(self.config.prediction_decay), 1e-3) ** -self.num_predicted_in_row
            inflation = float(self.config.prediction_inflation) * doubt
            covariance = inflation * max(scale, 1.0) ** 2 * self._motion_covariance
        return step, covariance

    def _deskew(
        self, points: np.ndarray, stamp_ns: int, times_s: np.ndarray | None
    ) -> tuple[np.ndarray, bool, str]:
        """The points moved to the stamp (when deskewing applies), whether they were, and why
        given times were not used."""
        if times_s is None or not self.config.deskew:
            return points, False, ''
        # A frame that resets the tracker (backwards stamp, requested) has no motion to use.
        resetting = self._pending_reset is not None or (
            self._last_stamp_ns is not None and stamp_ns < self._last_stamp_ns
        )
        if self._motion is None or resetting:
            return points, False, ''
        if not self._deskew_motions:
            return points, False, 'no time base for the motion (equal stamps)'
        dt_s = self._deskew_motions[-1][1]
        try:
            motion = mean_motion(self._deskew_motions, dt_s)
            return deskew_points(points, times_s, motion, dt_s), True, ''
        except InputError as err:
            return points, False, str(err)

    def _deskew_reference(self) -> None:
        """Deskew and prepare again the reference taken as measured (see the module docstring)."""
        (raw, times), self._reference_skew = self._reference_skew, None
        dt_s = self._deskew_motions[-1][1]
        motion = mean_motion(self._deskew_motions, dt_s)
        try:
            self._reference = self.registrar.prepare(deskew_points(raw, times, motion, dt_s))
        except InputError:
            pass  # keep the measured reference: its times were refused for the current frame too

    def _take_reference(self, prepared: Any, stamp_ns: int, keep_motion: bool = False) -> None:
        """Make ``prepared`` the reference at the current pose; forget the motion prior (and
        the predicted frames in a row) unless ``keep_motion`` (a re-initialisation)."""
        if not keep_motion:
            self._motion = None
            self._motion_covariance = None
            self.num_predicted_in_row = 0
        self._reference_covariance = _copy(self._pose_covariance)
        self._deskew_motions = []
        self._T_odom_reference = self._T_odom.copy()
        self._reference = prepared
        self._reference_stamp_ns = stamp_ns
        self._last_stamp_ns = stamp_ns
        self.num_invalid_in_row = 0
