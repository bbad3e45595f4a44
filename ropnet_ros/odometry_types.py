"""ROS-free records of the frame tracker: its registrar protocols, config, status and result."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ropnet_core.errors import InputError

MAP_BACKENDS = ('auto', 'numpy', 'small_gicp')
"""Values of ``MapTrackingConfig.backend``."""

__all__ = [
    'MAP_BACKENDS',
    'MOTION_PRIORS',
    'TRACKING_TARGETS',
    'MapTrackingConfig',
    'RegistrarLike',
    'RegistrationLike',
    'TrackResult',
    'TrackStatus',
    'TrackedFrame',
    'TrackerConfig',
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
TRACKING_TARGETS = ('previous', 'local_map')


@dataclass(frozen=True)
class MapTrackingConfig:
    """Registration against the local map (``TrackerConfig.target == 'local_map'``).

    Attributes:
        voxel_size_m: the map's voxel edge (m); frames go into the map voxelised at half of
            it and are registered voxelised at 1.5 times it (as KISS-ICP).
        max_points_per_voxel: most points a map voxel keeps. Memory bound: map points <=
            ``max_points_per_voxel`` x occupied voxels <= ``max_points_per_voxel`` x
            ``(2 radius_m / voxel_size_m + 1)^3``.
        radius_m: map points farther than this from the sensor are dropped, and so are frame
            points beyond it (m).
        min_range_m: frame points nearer the sensor than this stay out of the map and of its
            registration (the robot's own body; m).
        max_correspondence_m: first gate of the map ICP (m; the final gate and the inlier
            distance are half a voxel).
        min_fitness: a map registration explaining less of the frame than this is a jerk or a
            drop-out: the network registers the frame instead.
        max_iters: most Gauss-Newton steps of the map ICP.
        backend: ``'auto'`` (small_gicp where it is installed, else numpy), ``'numpy'`` (a
            voxel hash of points with normals, point-to-plane ICP) or ``'small_gicp'`` (a
            Gaussian voxel map, VGICP; :mod:`ropnet_core.small_gicp_backend`).
        num_threads: small_gicp's OpenMP threads (the numpy backend ignores it).
    """

    voxel_size_m: float = 1.0
    max_points_per_voxel: int = 20
    radius_m: float = 100.0
    min_range_m: float = 0.0
    max_correspondence_m: float = 2.0
    min_fitness: float = 0.5
    max_iters: int = 20
    backend: str = 'auto'
    num_threads: int = 1

    def __post_init__(self) -> None:
        for name in ('voxel_size_m', 'radius_m', 'max_correspondence_m'):
            value = float(getattr(self, name))
            if not (np.isfinite(value) and value > 0.0):
                raise InputError(f'local_map.{name} must be > 0, got {value}')
        if not 0.0 <= float(self.min_range_m) < float(self.radius_m):
            raise InputError(
                f'local_map.min_range_m must be in [0, radius_m), got {self.min_range_m}'
            )
        if not 0.0 <= float(self.min_fitness) <= 1.0:
            raise InputError(f'local_map.min_fitness must be in [0, 1], got {self.min_fitness}')
        if int(self.max_points_per_voxel) < 1 or int(self.max_iters) < 1:
            raise InputError('local_map.max_points_per_voxel and max_iters must be >= 1')
        if self.backend not in MAP_BACKENDS:
            raise InputError(
                f'local_map.backend must be one of {MAP_BACKENDS}, got {self.backend!r}'
            )
        if int(self.num_threads) < 1:
            raise InputError(f'local_map.num_threads must be >= 1, got {self.num_threads}')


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
            residual's variance; see :mod:`ropnet_ros.odometry_covariance`).
        prediction_inflation: factor (>= 1) on the last valid motion's covariance for a
            predicted step.
        remap_degenerate: keep the constrained directions of a registration rejected for
            degenerate geometry and take the others from the motion prior
            (:mod:`ropnet_ros.odometry_prediction`).
        degenerate_min_ratio: in (0, 1], an eigen-direction of the (scaled) information with
            at least this fraction of the largest eigenvalue counts as constrained.
        target: ``'previous'``: each frame is registered (by the registrar) onto the last good
            frame; ``'local_map'``: onto a local map of the recent frames by point-to-plane ICP
            from the motion prediction, the registrar taking over where the prediction is
            poor (see :mod:`ropnet_ros.odometry_map`).
        local_map: the map and its registration (``target='local_map'``).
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
    target: str = 'previous'
    local_map: MapTrackingConfig = field(default_factory=MapTrackingConfig)

    def __post_init__(self) -> None:
        if self.target not in TRACKING_TARGETS:
            raise InputError(f'target must be one of {TRACKING_TARGETS}, got {self.target!r}')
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
        degenerate_directions: of an OK frame, how many of the six directions the geometry
            left unconstrained (``remap_degenerate``): taken from the motion prior, or, before
            there is a motion, kept from the registration with its large covariance.
        registered_to: what the registration aligned the frame to: ``'frame'`` (the registrar,
            onto the reference frame), ``'local_map'`` (ICP onto the local map); '' without a
            registration.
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
    registered_to: str = ''


@dataclass
class TrackedFrame:
    """One frame on its way through ``FrameTracker.process`` (and kept as the reference).

    Attributes:
        stamp_ns: the frame's stamp (ns).
        deskewed: the points were corrected to the stamp.
        points: the points given to the registrar.
        deskew_error: why per-point times were given but not used ('' otherwise).
        skew: the measured points and their times when the frame had times but was not
            deskewed (a reference to deskew later), else None.
        prepared: the registrar's prepared cloud; None until the registrar needs it.
    """

    stamp_ns: int
    deskewed: bool
    points: np.ndarray
    deskew_error: str
    skew: tuple[np.ndarray, np.ndarray] | None
    prepared: Any = None

    def extra(self) -> dict[str, Any]:
        """The :class:`TrackResult` fields every status reports."""
        return {
            'deskewed': self.deskewed,
            'points': self.points,
            'deskew_error': self.deskew_error,
        }
