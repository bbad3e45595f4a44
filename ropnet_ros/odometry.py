"""ROS-free frame-to-frame tracker shared by ``register_node`` and bag replay.

Each frame is registered as the source to the previous frame as the target, and the relative
motions are chained into an odometry pose::

    T_odom_current = T_odom_prev @ T_prev_current

Rules:
    * The first frame (and the first frame after a reset) becomes the reference; its pose is
      the current odometry pose (identity at start).
    * A frame's prepared cloud is computed once and reused when the frame becomes the target.
      With ``target='local_map'`` a frame is prepared for the registrar only when the registrar
      registers it or onto it (and at start-up and after a reset, where it does next): a frame
      the map registers needs only the map's own voxel downsampling and range crop.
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
      frame at the stamp (:mod:`ropnet_ros.odometry_prediction` has the rules); the pose then
      refers to the stamp.

Covariances: of each relative pose and of the chained pose, in the right twist of the current
frame (:mod:`ropnet_ros.odometry_covariance` has the rules). Degenerate geometry
(``remap_degenerate``, off by default): :mod:`ropnet_ros.odometry_prediction` has the rules.

Targets: with ``target='local_map'`` frames are registered onto a local map of the recent frames
by ICP from the motion prediction and the registrar takes over where the prediction is poor
(start-up, reset, drop-out, a failed map registration); :mod:`ropnet_ros.odometry_map` has the
rules. The pose, covariance, prediction and deskewing rules above hold for both targets.

Frames (REP-105): the tracker works in the sensor (cloud) frame. With the sensor rigidly
mounted at ``X = T_base_sensor`` and the odometry frame on the base at the first frame, the base
pose is ``T_odom_base = X @ T_odom_sensor @ X^-1`` (:func:`base_pose`), where ``T_odom_sensor``
is the tracker's pose (the sensor's motion since the first frame).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ropnet_core.errors import InputError, RegistrationError
from ropnet_core.registration import RIGID_TOL, rigidity_error
from ropnet_ros.odometry_covariance import propagate_covariance, relative_covariance
from ropnet_ros.odometry_map import DROP_OUT_FRAMES, MapTracking
from ropnet_ros.odometry_motion import (
    adjoint,
    base_pose,
    parse_extrinsic,
    rigid_inverse,
    scale_motion,
)
from ropnet_ros.odometry_prediction import (
    DESKEW_MOTIONS,
    Motion,
    added_prediction_covariance,
    deskew_frame,
    motion_prior,
    points_for_map,
    predicted_step,
    remap_degenerate,
)
from ropnet_ros.odometry_types import (
    MOTION_PRIORS,
    TRACKING_TARGETS,
    MapTrackingConfig,
    RegistrarLike,
    RegistrationLike,
    TrackedFrame,
    TrackerConfig,
    TrackResult,
    TrackStatus,
)

__all__ = [
    'MOTION_PRIORS',
    'TRACKING_TARGETS',
    'FrameTracker',
    'MapTrackingConfig',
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


def _copy(matrix: np.ndarray | None) -> np.ndarray | None:
    return None if matrix is None else matrix.copy()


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
        self._reference: TrackedFrame | None = None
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
        self._motion: Motion | None = None
        """The last valid relative motion and the seconds it took (the motion prior)."""
        self._deskew_motions: list[Motion] = []
        """The last valid motions with a positive duration (deskewing)."""
        self._reference_skew: tuple[np.ndarray, np.ndarray] | None = None
        """Points and point times of a reference taken as measured although it had times."""
        self.num_map_registrations = 0
        """Valid registrations onto the local map."""
        self.num_frame_registrations = 0
        """Frames the registrar registered (valid or not)."""
        self.num_prepared = 0
        """Frames prepared for the registrar (with a local map, fewer than the frames)."""
        self._map = (
            MapTracking(self.config.local_map) if self.config.target == 'local_map' else None
        )

    @property
    def local_map(self) -> MapTracking | None:
        """The local map and its registration (``target='local_map'``), else None."""
        return self._map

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
        frame = self._prepare(points, stamp_ns, point_times_s)
        reset_reason, restart_pose = self._reset_reason(stamp_ns)
        if self._reference is None or reset_reason:
            return self._restart(frame, reset_reason, restart_pose)

        # Register current (source) onto the reference (target).
        dt_s = (stamp_ns - self._reference_stamp_ns) / 1e9
        last_stamp_ns, self._last_stamp_ns = self._last_stamp_ns, stamp_ns
        dt_frame_ns = stamp_ns - last_stamp_ns
        registration, valid, reason, target = self._register_to_target(frame, dt_s, last_stamp_ns)
        remapped = None
        if not valid and self.config.remap_degenerate and reason.startswith('degenerate geometry'):
            remapped = self._remap(registration, dt_frame_ns)
            valid = remapped is not None
        if valid:
            return self._accept(frame, registration, remapped, dt_s, target)
        return self._predict_or_hold(frame, registration, reason, dt_s, dt_frame_ns, target)

    def _prepare(
        self, points: np.ndarray, stamp_ns: int, point_times_s: np.ndarray | None
    ) -> TrackedFrame:
        """The frame deskewed (where that applies) and, unless a local map may register it,
        prepared; counted as processed."""
        measured = points
        points, deskewed, deskew_error = self._deskew(points, stamp_ns, point_times_s)
        restarting = self._reference is None or self._pending_reset is not None
        restarting |= self._last_stamp_ns is not None and stamp_ns < self._last_stamp_ns
        prepared = None
        if self._map is None or restarting:
            prepared = self.registrar.prepare(points)
            self.num_prepared += 1
        self.num_frames += 1
        self.num_deskewed += deskewed
        skew = (
            (measured, point_times_s)
            if point_times_s is not None and self.config.deskew and not deskewed
            else None
        )
        return TrackedFrame(stamp_ns, deskewed, points, deskew_error, skew, prepared)

    def _prepared(self, frame: TrackedFrame) -> Any:
        """The frame's prepared cloud, prepared now if it was not yet.

        Raises:
            InputError: the registrar refuses the cloud.
        """
        if frame.prepared is None:
            frame.prepared = self.registrar.prepare(frame.points)
            self.num_prepared += 1
        return frame.prepared

    def _reset_reason(self, stamp_ns: int) -> tuple[str, bool]:
        """Why the frame resets the tracker ('' when it does not) and whether the pose
        restarts: a requested reset, or time went backwards (a bag looping)."""
        reset_reason = ''
        restart_pose = self.config.restart_pose_on_reset
        if self._pending_reset is not None and self._reference is not None:
            reset_reason, restart_pose = 'reset requested', self._pending_reset
        elif self._last_stamp_ns is not None and stamp_ns < self._last_stamp_ns:
            reset_reason = (
                f'stamp went backwards by {(self._last_stamp_ns - stamp_ns) / 1e9:.3f} s'
            )
        self._pending_reset = None
        return reset_reason, restart_pose

    def _restart(self, frame: TrackedFrame, reset_reason: str, restart_pose: bool) -> TrackResult:
        """The first frame, or a reset: the frame becomes the reference (FIRST / RESET)."""
        if reset_reason:
            self.num_resets += 1
            if restart_pose:
                self._T_odom = np.eye(4)
                self._pose_covariance = np.zeros((6, 6))
        self._take_reference(frame)
        self._reference_skew = frame.skew
        self._restart_map(frame)
        return TrackResult(
            T_odom_current=self._T_odom.copy(),
            T_prev_current=np.eye(4),
            registration=None,
            stamp_ns=frame.stamp_ns,
            status=TrackStatus.RESET if reset_reason else TrackStatus.FIRST,
            reason=reset_reason,
            pose_covariance=_copy(self._pose_covariance),
            **frame.extra(),
        )

    def _register(
        self, frame: TrackedFrame, dt_s: float, last_stamp_ns: int
    ) -> tuple[RegistrationLike | None, bool, str]:
        """The registrar's result on the frame, whether it is valid, and why not.

        Raises:
            InputError: the registrar refuses the cloud; the frame leaves no trace.
        """
        prior = self._prior(dt_s, frame.stamp_ns - last_stamp_ns)
        if frame.deskewed and self._reference_skew is not None:
            self._deskew_reference()
        try:
            source = self._prepared(frame)
            # A reference the map took without the registrar may be one it refuses.
            target, refused = self._reference_prepared()
            if target is None:
                return None, False, refused
            # Without a prior, the two-argument call: registrars written before ``initial``
            # existed keep working while the prior is off (the default).
            if prior is None:
                registration = self.registrar.register(source, target)
            else:
                registration = self.registrar.register(source, target, initial=prior)
            valid = bool(registration.valid)
            reason = '' if valid else (str(registration.reason) or 'invalid')
            if valid and rigidity_error(registration.T_target_source) > RIGID_TOL:
                valid, reason = False, 'transform is not a finite rigid motion'
        except InputError:
            # The cloud is refused, as by prepare: leave no trace of this frame.
            self.num_frames -= 1
            self.num_deskewed -= frame.deskewed
            self._last_stamp_ns = last_stamp_ns
            raise
        except RegistrationError as err:
            registration, valid, reason = None, False, str(err)
        except Exception as err:  # noqa: BLE001 (a registrar bug must not move or stop odometry)
            registration, valid = None, False
            reason = f'registrar failed: {type(err).__name__}: {err}'
        return registration, valid, reason

    def _register_to_target(
        self, frame: TrackedFrame, dt_s: float, last_stamp_ns: int
    ) -> tuple[RegistrationLike | None, bool, str, str]:
        """:meth:`_register`'s result and what the frame was registered to (``'frame'`` or
        ``'local_map'``): with a local map, the map and the registrar in the order of
        :mod:`ropnet_ros.odometry_map`, the first valid one kept.

        Raises:
            InputError: the registrar refuses the cloud; the frame leaves no trace.
        """
        if self._map is None or not self._map.ready:
            self.num_frame_registrations += 1
            return (*self._register(frame, dt_s, last_stamp_ns), 'frame')
        dt_frame_ns = frame.stamp_ns - last_stamp_ns
        T_predicted = self._T_odom @ self._predicted_step(dt_frame_ns)[0]
        poor = self._motion is None or self.num_predicted_in_row > 0
        if not poor and self._motion is not None and self._motion[1] > 0.0:
            poor = dt_frame_ns / 1e9 > DROP_OUT_FRAMES * self._motion[1]
        reasons: dict[str, str] = {}
        for target in ('frame', 'local_map') if poor else ('local_map', 'frame'):
            if target == 'local_map':
                registration = self._map.register(
                    frame.points, T_predicted, self._T_odom_reference
                )
                valid, reasons[target] = registration.valid, registration.reason
            else:
                self.num_frame_registrations += 1
                registration, valid, reasons[target] = self._register(frame, dt_s, last_stamp_ns)
            if valid:
                self.num_map_registrations += target == 'local_map'
                return registration, True, '', target
        # The registrar's reason first: the degenerate-geometry remapping reads it.
        return registration, False, f'{reasons["frame"]} ({reasons["local_map"]})', target

    def _restart_map(self, frame: TrackedFrame) -> None:
        """The local map restarts from the frame at the current pose (first, reset, re-init)."""
        if self._map is not None:
            self._map.clear()
            self._map.insert(frame.points, self._T_odom, skewed=frame.skew is not None)

    def _accept(
        self,
        frame: TrackedFrame,
        registration: Any,
        remapped: tuple[np.ndarray, np.ndarray | None, int] | None,
        dt_s: float,
        target: str,
    ) -> TrackResult:
        """A valid (or remapped) registration: the pose moves, the frame becomes the reference."""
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
        self._reference, self._reference_stamp_ns = frame, frame.stamp_ns
        self._reference_skew = frame.skew
        if self._map is not None:
            points, skewed = points_for_map(frame.points, frame.skew, self._deskew_motions)
            self._map.insert(points, self._T_odom, skewed=skewed)
        return TrackResult(
            T_odom_current=self._T_odom.copy(),
            T_prev_current=T_prev_current.copy(),
            registration=registration,
            stamp_ns=frame.stamp_ns,
            status=TrackStatus.OK,
            dt_s=dt_s,
            relative_covariance=_copy(covariance),
            pose_covariance=_copy(self._pose_covariance),
            degenerate_directions=degenerate_directions,
            registered_to=target,
            **frame.extra(),
        )

    def _predict_or_hold(
        self,
        frame: TrackedFrame,
        registration: RegistrationLike | None,
        reason: str,
        dt_s: float,
        dt_frame_ns: int,
        target: str,
    ) -> TrackResult:
        """An invalid registration: the pose is predicted (or held); the last good frame stays
        the reference unless too many fail."""
        self.num_invalid += 1
        self.num_invalid_in_row += 1
        predicted = self.config.predict_on_invalid
        T_reference_current = np.eye(4)
        covariance = None
        if predicted:
            T_reference_current, covariance = self._predict(dt_frame_ns)
        reinitialised = self.num_invalid_in_row >= self.config.max_invalid_in_row
        if reinitialised:
            self.num_reinitialisations += 1
            self._take_reference(frame, keep_motion=True)
            self._reference_skew = frame.skew
            self._restart_map(frame)
        return TrackResult(
            T_odom_current=self._T_odom.copy(),
            T_prev_current=T_reference_current,
            registration=registration,
            stamp_ns=frame.stamp_ns,
            status=TrackStatus.PREDICTED if predicted else TrackStatus.INVALID,
            dt_s=dt_s,
            reinitialised=reinitialised,
            reason=reason,
            predicted_in_row=self.num_predicted_in_row if predicted else 0,
            relative_covariance=covariance,
            pose_covariance=_copy(self._pose_covariance) if predicted else None,
            registered_to=target if registration is not None else '',
            **frame.extra(),
        )

    def _predict(self, dt_frame_ns: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Move the pose by the predicted step: ``T_reference_current`` and its covariance."""
        step, step_covariance = self._predicted_step(dt_frame_ns, True)
        self._T_odom = self._T_odom @ step
        T_reference_current = rigid_inverse(self._T_odom_reference) @ self._T_odom
        self._pose_covariance = propagate_covariance(self._pose_covariance, step, step_covariance)
        # The prediction's covariance from the reference: that of the pose, less the
        # reference's (both in the current frame).
        covariance = None
        if self._pose_covariance is not None and self._reference_covariance is not None:
            Ad = adjoint(rigid_inverse(T_reference_current))
            covariance = self._pose_covariance - Ad @ self._reference_covariance @ Ad.T
        self.num_predicted += 1
        self.num_predicted_in_row += 1
        return T_reference_current, covariance

    def _prior(self, dt_s: float, dt_frame_ns: int) -> np.ndarray | None:
        """The guess of ``T_reference_current`` handed to the registrar, or None.

        After predicted frames: the predicted pose of the current frame relative to the kept
        reference. Otherwise, with ``motion_prior='constant_velocity'``, the last motion scaled
        to ``dt_s`` (s since the reference); None without a prior or a motion yet.
        """
        if self.num_predicted_in_row > 0:
            T_predicted = self._T_odom @ self._predicted_step(dt_frame_ns)[0]
            return rigid_inverse(self._T_odom_reference) @ T_predicted
        if self.config.motion_prior == 'none':
            return None
        return motion_prior(self._motion, dt_s)

    def _remap(
        self, registration: Any, dt_frame_ns: int
    ) -> tuple[np.ndarray, np.ndarray | None, int] | None:
        """``(T_reference_current, covariance, directions from the prior)`` of a registration
        rejected for degenerate geometry (see the module docstring), or None when it has no
        usable rigid estimate or information matrix."""
        if self._motion is None:  # no motion prior yet: nothing to take directions from
            return remap_degenerate(
                registration,
                None,
                None,
                self.config.degenerate_min_ratio,
                self.config.covariance_scale,
            )
        step, step_covariance = self._predicted_step(dt_frame_ns, True)
        T_reference_last = rigid_inverse(self._T_odom_reference) @ self._T_odom
        prior_covariance = step_covariance
        if self.num_predicted_in_row > 0 and step_covariance is not None:
            prior_covariance = added_prediction_covariance(
                self._pose_covariance,
                self._reference_covariance,
                T_reference_last,
                step,
                step_covariance,
            )
        return remap_degenerate(
            registration,
            T_reference_last @ step,
            prior_covariance,
            self.config.degenerate_min_ratio,
            self.config.covariance_scale,
        )

    def _predicted_step(
        self, dt_frame_ns: int, with_covariance: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """:func:`ropnet_ros.odometry_prediction.predicted_step` from the tracker's state."""
        return predicted_step(
            self._motion,
            self._motion_covariance,
            dt_frame_ns,
            self.num_predicted_in_row,
            self.config.prediction_decay,
            self.config.prediction_inflation,
            with_covariance,
        )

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
        return deskew_frame(points, times_s, self._deskew_motions)

    def _deskew_reference(self) -> None:
        """Deskew and prepare again the reference taken as measured (see the module docstring)."""
        (raw, times), self._reference_skew = self._reference_skew, None
        points, deskewed, _ = deskew_frame(raw, times, self._deskew_motions)
        if deskewed and self._reference is not None:
            try:
                self._reference.prepared = self.registrar.prepare(points)
                self._reference.points = points
                self.num_prepared += 1
            except InputError:
                pass  # keep the measured reference: the registrar refuses the deskewed one

    def _reference_prepared(self) -> tuple[Any, str]:
        """The reference's prepared cloud and '', or None and why the registrar refuses it."""
        try:
            return self._prepared(self._reference), ''
        except InputError as err:
            return None, f'the reference cannot be prepared: {err}'

    def _take_reference(self, frame: TrackedFrame, keep_motion: bool = False) -> None:
        """Make ``frame`` the reference at the current pose; forget the motion prior (and
        the predicted frames in a row) unless ``keep_motion`` (a re-initialisation)."""
        if not keep_motion:
            self._motion = None
            self._motion_covariance = None
            self.num_predicted_in_row = 0
        self._reference_covariance = _copy(self._pose_covariance)
        self._deskew_motions = []
        self._T_odom_reference = self._T_odom.copy()
        self._reference = frame
        self._reference_stamp_ns = frame.stamp_ns
        self._last_stamp_ns = frame.stamp_ns
        self.num_invalid_in_row = 0
