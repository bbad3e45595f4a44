"""``register_node``: frame-to-frame ROPNet odometry on a ``sensor_msgs/PointCloud2`` stream.

Subscribes:
    ``points`` (sensor_msgs/PointCloud2; remap it). QoS from ``qos.reliability`` and
    ``qos.depth`` (default: the sensor-data profile, best effort, depth 5). Points with a
    non-finite coordinate or at exactly (0, 0, 0) (a beam without a return, as Ouster drivers
    write it) are dropped; ``normal_x/y/z``, when present, are passed on to the
    registrar with the points.

Publishes (every output stamped with the input cloud's ``header.stamp``):
    ``~/relative_transform`` (geometry_msgs/TransformStamped): previous frame <- current frame;
        ``header.frame_id`` is the previous cloud's frame, ``child_frame_id`` the current one's.
        Only for registered frames.
    ``~/odometry`` (nav_msgs/Odometry): the pose of ``base_frame`` (empty: the cloud's frame)
        in ``odom_frame``, body twist from the relative motion and the stamp difference,
        covariances from the registration's information matrix where the registrar gives one
        (the pose covariance accumulated, in the odometry frame's axes; see
        :func:`ropnet_ros.messages.build_frame_outputs`), else from ``covariance.*`` (scaled by
        1 / fitness when ``covariance.scale_by_quality``). For an invalid registration the
        pose predicted with the motion prior (status ``predicted``), its covariance inflated;
        nothing when prediction is off (the pose did not move). Frames follow REP-105:
        registration runs in the sensor (cloud) frame and the base pose is
        ``X @ T_odom_sensor @ X^-1`` with ``X = T_base_sensor``, so that the odometry frame is
        the base at the first frame. ``X`` comes from tf2 (``base_frame <- header.frame_id``,
        looked up at the first cloud and again when the frame id changes) where ``tf2_ros`` is
        importable, else (or while the lookup fails) from ``frames.sensor_to_base``.
    ``~/path`` (nav_msgs/Path): the last ``path.max_length`` published base poses.
    TF ``odom_frame -> base_frame`` when ``publish_tf`` and ``tf2_ros`` is importable (else one
        warning), for the same frames as the odometry; ``frames.invert_tf`` sends the inverse
        ``base_frame -> odom_frame`` instead, for robots whose odometry frame already has a
        parent.
    ``~/overlap_cloud`` (sensor_msgs/PointCloud2, the current frame's header): the registered
        points with ``x, y, z``, ``overlap`` (float32 in [0, 1]), ``rgb`` (packed colour of the
        overlap) and ``representative`` (uint8, the points TFMR kept).
    ``/diagnostics`` (diagnostic_msgs/DiagnosticArray) every ``diagnostics.period_s``.

Services:
    ``~/reset`` (std_srvs/Trigger): the next frame becomes the reference; the pose continues or
    restarts at identity (``tracking.reset_restarts_pose``).

Deskewing (``deskew.enabled``): a cloud with a per-point time field (``t``, ``time``,
``timestamp`` or ``offset_time``, or ``deskew.time_field`` with ``deskew.time_unit`` and
``deskew.time_base``) is corrected to its ``header.stamp`` at the mean velocity of the last two
registered motions (:mod:`ropnet_core.deskew`) before registration; the pose refers to the
stamp.
Clouds without a time field are registered as measured (said once in the log).

Faults of the input stream (a cloud with no usable point, a stamp going backwards, a
``frame_id`` or field layout change) are logged as warnings, counted and named in
``/diagnostics`` (``last fault``; the status is WARN until the tracker takes a frame again); the
next good cloud is registered as usual. A default registrar that cannot be built (a checkpoint
that does not load) leaves the node running without one: every cloud is refused, the
diagnostics say ERROR with the reason, and the registrar is built again every
``checkpoint_retry_s`` (5 s) until it loads; with ``checkpoint_retry_s`` 0 the node stops at
start instead (``main`` exits with 1).

The subscription callback only stores the newest message (older unprocessed ones are dropped and
counted, ``frames dropped`` in the diagnostics); a worker thread converts, tracks and publishes
it, so a slow registration never builds a backlog. :meth:`RegisterNode.process_cloud` does the
same synchronously.
"""

from __future__ import annotations

import collections
import dataclasses
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from ropnet_core.errors import InputError, RegistrationError, RopnetError
from ropnet_ros.messages import (
    build_frame_outputs,
    make_header,
    make_path,
    rclpy_message_types,
)
from ropnet_ros.node_frames import (
    THROTTLE_S,
    SensorExtrinsic,
    TransformBroadcasterLike,
    TransformLookupLike,
    transform_to_matrix,
)
from ropnet_ros.node_input import CloudIntake, DecodedCloud
from ropnet_ros.node_parameters import build_parser, declare_parameters, validate_parameters
from ropnet_ros.node_stats import (
    NodeStats,
    diagnostic_summary,
    diagnostic_values,
    input_rate_hz,
    record_frame,
)
from ropnet_ros.node_tf import make_tf_broadcaster, make_tf_buffer
from ropnet_ros.odometry import FrameTracker, RegistrarLike, TrackResult, TrackStatus
from ropnet_ros.params import (
    NodeSettings,
    UnavailableRegistrar,
    build_registrar,
    tracker_config,
)

__all__ = [
    'NodeStats',
    'RegisterNode',
    'TransformBroadcasterLike',
    'TransformLookupLike',
    'main',
    'transform_to_matrix',
]

NODE_NAME = 'register_node'
RATE_WINDOW = 20
"""Arrivals over which the input rate is measured."""


class RegisterNode(Node):
    """The ``register_node`` node (see the module docstring).

    Args:
        registrar: registrar to use; None builds ``ropnet_core.registrar.Registrar`` from the
            parameters.
        tf_broadcaster: TF broadcaster to use; None creates a ``tf2_ros.TransformBroadcaster``
            when ``publish_tf`` is true and ``tf2_ros`` is importable.
        tf_buffer: where ``base_frame <- cloud frame`` is looked up; None creates a
            ``tf2_ros.Buffer`` and ``TransformListener`` when ``tf2_ros`` is importable (else
            ``frames.sensor_to_base`` is the extrinsic).
        threaded: process subscribed clouds in a worker thread (newest wins); False processes
            them in the subscription callback.
        registrar_retry_s: what happens when the default registrar cannot be built: a
            period (s, > 0): the node starts without one (clouds refused, diagnostics ERROR)
            and builds it again at that period until it loads; 0: the error is raised; None:
            the ``checkpoint_retry_s`` parameter decides.
        node_name: the node's name.
        **node_kwargs: passed to ``rclpy.node.Node`` (``context``, ``namespace``,
            ``parameter_overrides``, ``cli_args``...).

    Raises:
        ParameterError: a parameter override is invalid.
        RopnetError: the default registrar cannot be built (e.g. ``CheckpointError``).
    """

    def __init__(
        self,
        registrar: RegistrarLike | None = None,
        *,
        tf_broadcaster: TransformBroadcasterLike | None = None,
        tf_buffer: TransformLookupLike | None = None,
        threaded: bool = True,
        registrar_retry_s: float | None = None,
        node_name: str = NODE_NAME,
        **node_kwargs: Any,
    ) -> None:
        super().__init__(node_name, **node_kwargs)
        self.types = rclpy_message_types()
        self.stats = NodeStats()
        self._process_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._registrar_retry: Any = None
        try:
            self._settings = declare_parameters(self)
            try:
                self._registrar = self._make_registrar(registrar)
            except RopnetError as err:
                if registrar_retry_s is None:
                    registrar_retry_s = self._settings.values['checkpoint_retry_s']
                if registrar is not None or float(registrar_retry_s) == 0.0:
                    raise
                self._registrar = self._registrar_unavailable(err, registrar_retry_s)
        except BaseException:
            # Nothing else is created yet; release the node handle before reporting.
            super().destroy_node()
            raise
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        self.tracker = FrameTracker(self._registrar, tracker_config(self._settings))
        self._tf_broadcaster = tf_broadcaster
        self._tf_unavailable_warned = False
        self._previous_frame_id = ''
        self._tf_buffer = tf_buffer
        self._tf_listener: Any = None
        if tf_buffer is None:
            self._tf_buffer, self._tf_listener = make_tf_buffer(self)
        self._extrinsic = SensorExtrinsic()
        self.intake = CloudIntake(
            self.stats, self._state_lock, lambda: self.get_logger(), lambda: self._settings.values
        )
        self._path_poses: collections.deque[Any] = collections.deque(
            maxlen=max(1, self._settings.values['path.max_length'])
        )

        self._pending: tuple[PointCloud2, float] | None = None
        self._pending_reset: bool | None = None
        self._arrivals: collections.deque[float] = collections.deque(maxlen=RATE_WINDOW)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._create_interfaces(node_name, threaded)
        if self.stats.registrar_error:
            self._registrar_retry = self.create_timer(
                float(registrar_retry_s), self.retry_registrar
            )

    def _make_registrar(self, registrar: RegistrarLike | None) -> RegistrarLike:
        """The given registrar, or the one the parameters describe (compiled if asked)."""
        compiling = registrar is None and self._settings.values['registration.compile']
        if compiling:
            self.get_logger().info(
                'registration.compile: compiling the network (seconds to a minute)'
            )
        registrar = registrar if registrar is not None else build_registrar(self._settings)
        if compiling and not getattr(registrar, 'compiled', False):
            self.get_logger().warning(
                'registration.compile: no C++ compiler found, the network runs uncompiled'
            )
        return registrar

    def _registrar_unavailable(self, err: RopnetError, retry_s: float) -> RegistrarLike:
        """The stand-in that refuses every cloud while the registrar cannot be built."""
        if not float(retry_s) > 0.0:
            raise ValueError(f'registrar_retry_s must be > 0, got {retry_s}') from err
        self.stats.registrar_error = str(err)
        self.get_logger().error(
            f'cannot build the registrar: {err}; clouds are refused until it loads '
            f'(tried again every {float(retry_s):g} s)'
        )
        return UnavailableRegistrar(err)

    def retry_registrar(self) -> bool:
        """Build the default registrar again after it failed; True once one is in use."""
        if not self.stats.registrar_error:
            return True
        try:
            registrar = self._make_registrar(None)
        except RopnetError as err:
            with self._state_lock:
                self.stats.registrar_error = str(err)
            self.get_logger().error(
                f'registrar still unavailable: {err}', throttle_duration_sec=THROTTLE_S
            )
            return False
        with self._process_lock:
            self._registrar = self.tracker.registrar = registrar
            self.tracker.reset()
        with self._state_lock:
            self.stats.registrar_error = ''
        if self._registrar_retry is not None:
            self._registrar_retry.cancel()
        self.get_logger().info('registrar built: clouds are registered from now on')
        return True

    def _create_interfaces(self, node_name: str, threaded: bool) -> None:
        """Publishers, the reset service, the diagnostics timer, the worker, the subscription."""
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=self._settings.qos_depth,
            reliability=(
                ReliabilityPolicy.RELIABLE
                if self._settings.qos_reliability == 'reliable'
                else ReliabilityPolicy.BEST_EFFORT
            ),
            durability=DurabilityPolicy.VOLATILE,
        )
        self.relative_pub = self.create_publisher(TransformStamped, '~/relative_transform', 10)
        self.odometry_pub = self.create_publisher(Odometry, '~/odometry', 10)
        self.path_pub = self.create_publisher(Path, '~/path', 10)
        self.overlap_pub = self.create_publisher(PointCloud2, '~/overlap_cloud', 10)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.reset_srv = self.create_service(Trigger, '~/reset', self._on_reset)
        self.diagnostics_timer = self.create_timer(
            self._settings.diagnostics_period_s, self.publish_diagnostics
        )
        self._threaded = threaded
        self._worker: threading.Thread | None = None
        if threaded:
            self._worker = threading.Thread(
                target=self._work, name=f'{node_name}_worker', daemon=True
            )
            self._worker.start()
        self.subscription = self.create_subscription(PointCloud2, 'points', self._on_cloud, qos)
        if self._settings.publish_tf:
            self._ensure_tf_broadcaster()
        self.get_logger().info(
            f'listening on {self.subscription.topic_name} '
            f'({self._settings.qos_reliability}, depth {self._settings.qos_depth})'
        )

    # Parameters -------------------------------------------------------------------------------

    @property
    def settings(self) -> NodeSettings:
        """The validated parameters in force."""
        return self._settings

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        return validate_parameters(self._settings, parameters)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        values = dict(self._settings.values)
        values.update({p.name: p.value for p in parameters})
        previous, self._settings = self._settings, NodeSettings.from_values(values)
        self.tracker.config = tracker_config(self._settings)
        frames_changed = any(
            previous.values[name] != self._settings.values[name]
            for name in ('base_frame', 'frames.sensor_to_base')
        )
        if frames_changed:
            self._extrinsic.forget()
        if previous.values['path.max_length'] != self._settings.values['path.max_length']:
            with self._state_lock:
                self._path_poses = collections.deque(
                    self._path_poses, maxlen=max(1, self._settings.values['path.max_length'])
                )
        self.intake.forget_time_fields()
        if self._settings.publish_tf:
            self._ensure_tf_broadcaster()

    def _ensure_tf_broadcaster(self) -> None:
        if self._tf_broadcaster is not None or self._tf_unavailable_warned:
            return
        self._tf_broadcaster = make_tf_broadcaster(self)
        if self._tf_broadcaster is None:
            self._tf_unavailable_warned = True
            self.get_logger().warning(
                'publish_tf is true but tf2_ros is not importable; '
                'TF is not broadcast (odometry still is)'
            )

    # Frames -------------------------------------------------------------------------------------

    def sensor_to_base(self, cloud_frame: str) -> np.ndarray | None:
        """``T_base_sensor`` of a cloud's frame, or None when the base is the cloud's frame.

        tf2 is asked once per frame id (again when it changes); until a lookup succeeds, and
        without tf2, ``frames.sensor_to_base`` is used.
        """
        lookup = None if self._tf_buffer is None else self._lookup_transform
        return self._extrinsic.get(self._settings, cloud_frame, lookup, self.get_logger())

    def _lookup_transform(self, target_frame: str, source_frame: str) -> Any:
        """The newest ``TransformStamped`` ``target_frame <- source_frame`` from tf2."""
        from rclpy.time import Time

        return self._tf_buffer.lookup_transform(target_frame, source_frame, Time())

    # Input --------------------------------------------------------------------------------------

    def _on_cloud(self, msg: PointCloud2) -> None:
        now = time.monotonic()
        with self._state_lock:
            self.stats.received += 1
            self._arrivals.append(now)
            if self._threaded:
                # Newest wins: an unprocessed older message is replaced, never queued.
                if self._pending is not None:
                    self.stats.dropped += 1
                self._pending = (msg, now)
        if self._threaded:
            self._wake.set()
        else:
            self.process_cloud(msg, received_at=now)

    def _work(self) -> None:
        while not self._stop.is_set():
            if not self._wake.wait(timeout=0.1):
                continue
            with self._state_lock:
                self._wake.clear()
                pending, self._pending = self._pending, None
            if pending is None:
                continue
            try:
                self.process_cloud(pending[0], received_at=pending[1])
            except Exception as err:  # noqa: BLE001 (the worker must survive any frame)
                self.get_logger().error(
                    f'frame processing failed: {err!r}', throttle_duration_sec=THROTTLE_S
                )

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        restart = self._settings.reset_restarts_pose
        with self._state_lock:
            self._pending_reset = restart
        response.success = True
        response.message = 'the next frame becomes the reference; the pose ' + (
            'restarts at identity' if restart else 'continues'
        )
        self.get_logger().info(f'reset requested: {response.message}')
        return response

    # Processing ---------------------------------------------------------------------------------

    def process_cloud(self, msg: Any, received_at: float | None = None) -> TrackResult | None:
        """Convert, track and publish one cloud synchronously.

        Args:
            msg: a ``sensor_msgs/PointCloud2``.
            received_at: ``time.monotonic()`` at reception, for the latency; None: now.

        Returns:
            The tracker's result, or None when the message was malformed or the cloud refused
            (both counted and logged, throttled).
        """
        received_at = time.monotonic() if received_at is None else received_at
        with self._process_lock:
            start = time.monotonic()
            decoded = self.intake.take(msg)
            if decoded is None:
                return None
            with self._state_lock:
                reset, self._pending_reset = self._pending_reset, None
            if reset is not None:
                self.tracker.reset(restart_pose=reset)
            result = self._track(decoded)
            if result is None:
                return None
            self._publish(msg, decoded.cloud.points, result)
            self._record(msg, decoded.cloud.points.shape[0], result, start, received_at)
            return result

    def _track(self, decoded: DecodedCloud) -> TrackResult | None:
        """The tracker's result on the cloud; None when the registrar refuses it or fails
        (counted and logged, throttled)."""
        try:
            # Normals in the message (normal_x/y/z) go to the registrar with the points.
            return self.tracker.process(
                decoded.points_with_normals, decoded.stamp_ns, decoded.times_s
            )
        except (InputError, RegistrationError) as err:
            with self._state_lock:
                self.stats.rejected += 1
            self.intake.fault('refused', f'cloud refused by the registrar: {err}')
        except Exception as err:  # noqa: BLE001 (a registrar bug must not stop the node)
            with self._state_lock:
                self.stats.rejected += 1
            self.get_logger().error(
                f'registrar failed, frame skipped: {err!r}', throttle_duration_sec=THROTTLE_S
            )
        return None

    def _publish(self, msg: Any, points: np.ndarray, result: TrackResult) -> None:
        # Which messages go out is build_frame_outputs' policy, shared with bag replay.
        cloud_frame = str(msg.header.frame_id)
        outputs = build_frame_outputs(
            result,
            result.points[:, :3] if result.points is not None else points,
            msg.header.stamp,
            cloud_frame,
            self._previous_frame_id,
            self._settings,
            self.types,
            T_base_sensor=self.sensor_to_base(cloud_frame),
        )
        self._previous_frame_id = outputs.reference_frame
        if outputs.relative is not None:
            self.relative_pub.publish(outputs.relative)
        if outputs.odometry is not None:
            self.odometry_pub.publish(outputs.odometry)
        if outputs.pose is not None and self._settings.values['path.max_length'] > 0:
            with self._state_lock:
                self._path_poses.append(outputs.pose)
                poses = list(self._path_poses)
            self.path_pub.publish(
                make_path(
                    poses,
                    make_header(self.types, msg.header.stamp, self._settings.odom_frame),
                    self.types,
                )
            )
        if outputs.tf is not None and self._tf_broadcaster is not None:
            self._tf_broadcaster.sendTransform(outputs.tf)
        if outputs.overlap is not None:
            self.overlap_pub.publish(outputs.overlap)
        elif outputs.overlap_error:
            self.get_logger().warning(
                f'overlap cloud not published: {outputs.overlap_error}',
                throttle_duration_sec=THROTTLE_S,
            )

    def _record(
        self, msg: Any, points_used: int, result: TrackResult, start: float, received_at: float
    ) -> None:
        end = time.monotonic()
        with self._state_lock:
            record_frame(
                self.stats,
                self.tracker,
                result,
                (int(msg.height) * int(msg.width), points_used),
                end - start,
                end - received_at,
            )
        if result.status in (TrackStatus.INVALID, TrackStatus.PREDICTED):
            kept = 'predicted' if result.status is TrackStatus.PREDICTED else 'kept'
            self.get_logger().warning(
                f'invalid registration ({result.reason}); pose {kept}'
                + ('; current frame is the new reference' if result.reinitialised else ''),
                throttle_duration_sec=THROTTLE_S,
            )
        elif result.status is TrackStatus.RESET and result.reason.startswith('stamp'):
            self.intake.fault(
                'stamp', f'{result.reason}: tracker reset, the frame is the new reference'
            )
        elif result.status is TrackStatus.RESET:
            self.get_logger().info(f'tracker reset: {result.reason}')
        if result.deskew_error:
            self.get_logger().warning(
                f'frame not deskewed: {result.deskew_error}', throttle_duration_sec=THROTTLE_S
            )

    # Diagnostics --------------------------------------------------------------------------------

    def input_rate_hz(self) -> float:
        """Arrival rate of ``points`` over the last arrivals (Hz); NaN with fewer than two."""
        with self._state_lock:
            arrivals = list(self._arrivals)
        return input_rate_hz(arrivals)

    def diagnostic_status(self) -> DiagnosticStatus:
        """The node's ``DiagnosticStatus`` now."""
        rate = self.input_rate_hz()
        with self._state_lock:
            stats = dataclasses.replace(self.stats)
        values = diagnostic_values(stats, rate, self.tracker)
        level, message = diagnostic_summary(stats, self.tracker)
        return DiagnosticStatus(
            level=bytes([int(level)]),
            name=f'{self.get_name()}: registration',
            message=message,
            hardware_id=self.get_fully_qualified_name(),
            values=[KeyValue(key=k, value=v) for k, v in values.items()],
        )

    def publish_diagnostics(self) -> None:
        """Publish one ``/diagnostics`` message."""
        array = DiagnosticArray(status=[self.diagnostic_status()])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_pub.publish(array)

    # Shutdown -----------------------------------------------------------------------------------

    def destroy_node(self) -> None:
        """Stop the worker thread, then destroy the node."""
        self._stop.set()
        self._wake.set()
        if self._worker is not None and self._worker is not threading.current_thread():
            self._worker.join(timeout=5.0)
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    """Entry point; ``args`` as ``sys.argv`` (program name first). Returns the exit code."""
    argv = list(sys.argv if args is None else args)
    build_parser(NODE_NAME).parse_args(remove_ros_args(argv)[1:])
    rclpy.init(args=argv)
    node: RegisterNode | None = None
    try:
        node = RegisterNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (RopnetError, ImportError) as err:
        get_logger(NODE_NAME).error(f'{NODE_NAME} cannot start: {err}')
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
