"""ROS-free builders of the node's output messages, for rclpy and rosbags classes alike.

Every builder takes numpy arrays, a header and a :class:`MessageTypes` bundle of message classes;
:func:`rclpy_message_types` and :func:`rosbags_message_types` make the bundle for the two
families, so ``register_node`` and bag replay publish or write the same messages from one code
path. Both families accept every field as a keyword and ``float64[36]`` covariances as numpy
arrays; only ``PointCloud2.data`` differs, which :func:`ropnet_ros.pointcloud2.to_ros_msg`
handles.

:func:`build_frame_outputs` is the node's publishing policy (which messages go out for which
tracking status); the node publishes what it returns and bag replay writes it. Frames follow
REP-105: the odometry and TF are of ``base_frame`` in ``odom_frame``, derived from the sensor's
registration with the sensor-to-base extrinsic (:func:`ropnet_ros.odometry.base_pose`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ropnet_ros.errors import RopnetRosError
from ropnet_ros.message_covariance import (
    MIN_QUALITY,
    PREDICTED_INFLATION,
    _check_transform,
    covariance_matrix,
    published_pose_covariance,
    published_twist_covariance,
    se3_log,
    twist_from_relative,
)
from ropnet_ros.odometry import TrackResult, TrackStatus, base_pose
from ropnet_ros.params import NodeSettings
from ropnet_ros.pointcloud2 import overlap_colormap, pack_rgb, to_ros_msg

__all__ = [
    'MIN_QUALITY',
    'PREDICTED_INFLATION',
    'FrameOutputs',
    'MessageTypes',
    'build_frame_outputs',
    'covariance_matrix',
    'make_header',
    'make_odometry',
    'make_overlap_cloud',
    'make_path',
    'make_pose_stamped',
    'make_transform_stamped',
    'ns_to_stamp_parts',
    'published_pose_covariance',
    'published_twist_covariance',
    'rclpy_message_types',
    'rosbags_message_types',
    'se3_log',
    'stamp_to_ns',
    'twist_from_relative',
]


@dataclass(frozen=True)
class MessageTypes:
    """Message classes of one family (rclpy or a rosbags typestore)."""

    Time: type
    Header: type
    Vector3: type
    Quaternion: type
    Transform: type
    TransformStamped: type
    Point: type
    Pose: type
    PoseWithCovariance: type
    Twist: type
    TwistWithCovariance: type
    Odometry: type
    PointCloud2: type
    PointField: type
    PoseStamped: type
    Path: type


def rclpy_message_types() -> MessageTypes:
    """The rclpy message classes (imports the ROS message packages)."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import (
        Point,
        Pose,
        PoseStamped,
        PoseWithCovariance,
        Quaternion,
        Transform,
        TransformStamped,
        Twist,
        TwistWithCovariance,
        Vector3,
    )
    from nav_msgs.msg import Odometry, Path
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    return MessageTypes(
        Time=Time,
        Header=Header,
        Vector3=Vector3,
        Quaternion=Quaternion,
        Transform=Transform,
        TransformStamped=TransformStamped,
        Point=Point,
        Pose=Pose,
        PoseWithCovariance=PoseWithCovariance,
        Twist=Twist,
        TwistWithCovariance=TwistWithCovariance,
        Odometry=Odometry,
        PointCloud2=PointCloud2,
        PointField=PointField,
        PoseStamped=PoseStamped,
        Path=Path,
    )


def rosbags_message_types(typestore: Any) -> MessageTypes:
    """The classes of a rosbags typestore, e.g. ``get_typestore(Stores.ROS2_JAZZY)``."""
    names = {
        'Time': 'builtin_interfaces/msg/Time',
        'Header': 'std_msgs/msg/Header',
        'Vector3': 'geometry_msgs/msg/Vector3',
        'Quaternion': 'geometry_msgs/msg/Quaternion',
        'Transform': 'geometry_msgs/msg/Transform',
        'TransformStamped': 'geometry_msgs/msg/TransformStamped',
        'Point': 'geometry_msgs/msg/Point',
        'Pose': 'geometry_msgs/msg/Pose',
        'PoseWithCovariance': 'geometry_msgs/msg/PoseWithCovariance',
        'Twist': 'geometry_msgs/msg/Twist',
        'TwistWithCovariance': 'geometry_msgs/msg/TwistWithCovariance',
        'Odometry': 'nav_msgs/msg/Odometry',
        'PointCloud2': 'sensor_msgs/msg/PointCloud2',
        'PointField': 'sensor_msgs/msg/PointField',
        'PoseStamped': 'geometry_msgs/msg/PoseStamped',
        'Path': 'nav_msgs/msg/Path',
    }
    return MessageTypes(**{key: typestore.types[name] for key, name in names.items()})


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (``sec``, ``nanosec``) -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp_parts(stamp_ns: int) -> tuple[int, int]:
    """Integer nanoseconds -> ``(sec, nanosec)`` with ``0 <= nanosec < 1e9``."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nanosec


def make_header(types: MessageTypes, stamp: Any, frame_id: str) -> Any:
    """A ``std_msgs/Header`` with a copy of ``stamp`` (a Time of the same family)."""
    return types.Header(
        stamp=types.Time(sec=int(stamp.sec), nanosec=int(stamp.nanosec)), frame_id=str(frame_id)
    )


def _quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(R).as_quat()
    return -q if q[3] < 0 else q


def make_transform_stamped(
    T: np.ndarray, header: Any, child_frame_id: str, types: MessageTypes
) -> Any:
    """``geometry_msgs/TransformStamped`` of ``T_header_child``.

    Args:
        T: (4, 4) transform mapping ``child_frame_id`` points into ``header.frame_id`` (m).
        header: stamp and parent frame.
        child_frame_id: the child frame.
        types: message classes.
    """
    T = _check_transform(T)
    q = _quaternion_xyzw(T[:3, :3])
    transform = types.Transform(
        translation=types.Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        rotation=types.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )
    return types.TransformStamped(
        header=header, child_frame_id=str(child_frame_id), transform=transform
    )


def make_odometry(
    T_odom_child: np.ndarray,
    header: Any,
    child_frame_id: str,
    types: MessageTypes,
    twist: np.ndarray | None = None,
    pose_covariance: np.ndarray | None = None,
    twist_covariance: np.ndarray | None = None,
) -> Any:
    """``nav_msgs/Odometry`` of a pose and a body twist.

    Args:
        T_odom_child: (4, 4) pose of ``child_frame_id`` in ``header.frame_id`` (m).
        header: stamp and odometry frame.
        child_frame_id: the moving frame.
        types: message classes.
        twist: (6,) ``[vx, vy, vz, wx, wy, wz]`` in the child frame; None gives zeros.
        pose_covariance: (6, 6); None gives a zero matrix (unknown).
        twist_covariance: (6, 6); None gives a zero matrix (unknown).
    """
    pose = _pose(T_odom_child, types)
    twist = np.zeros(6) if twist is None else np.asarray(twist, dtype=np.float64)
    if twist.shape != (6,):
        raise RopnetRosError(f'twist must be (6,), got {twist.shape}')

    def flat(cov: np.ndarray | None) -> np.ndarray:
        cov = np.zeros((6, 6)) if cov is None else np.asarray(cov, dtype=np.float64)
        if cov.shape != (6, 6):
            raise RopnetRosError(f'covariance must be (6, 6), got {cov.shape}')
        return np.ascontiguousarray(cov).reshape(36).copy()

    velocity = types.Twist(
        linear=types.Vector3(x=float(twist[0]), y=float(twist[1]), z=float(twist[2])),
        angular=types.Vector3(x=float(twist[3]), y=float(twist[4]), z=float(twist[5])),
    )
    return types.Odometry(
        header=header,
        child_frame_id=str(child_frame_id),
        pose=types.PoseWithCovariance(pose=pose, covariance=flat(pose_covariance)),
        twist=types.TwistWithCovariance(twist=velocity, covariance=flat(twist_covariance)),
    )


def _pose(T: np.ndarray, types: MessageTypes) -> Any:
    T = _check_transform(T)
    q = _quaternion_xyzw(T[:3, :3])
    return types.Pose(
        position=types.Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=types.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )


def make_pose_stamped(T_frame_child: np.ndarray, header: Any, types: MessageTypes) -> Any:
    """``geometry_msgs/PoseStamped`` of a (4, 4) pose in ``header.frame_id`` (m)."""
    return types.PoseStamped(header=header, pose=_pose(T_frame_child, types))


def make_path(poses: list[Any], header: Any, types: MessageTypes) -> Any:
    """``nav_msgs/Path`` of ``PoseStamped`` messages (oldest first) in ``header.frame_id``."""
    return types.Path(header=header, poses=list(poses))


def make_overlap_cloud(
    points: np.ndarray,
    overlap_score: np.ndarray,
    representative_idx: np.ndarray,
    header: Any,
    types: MessageTypes,
) -> Any:
    """``sensor_msgs/PointCloud2`` of a frame coloured by its overlap score.

    Fields: ``x, y, z`` float32 (m), ``overlap`` float32 in [0, 1], ``rgb`` packed float32
    (:func:`ropnet_ros.pointcloud2.overlap_colormap`) and ``representative`` uint8 (1 for the
    points TFMR kept).

    Args:
        points: (N, 3) coordinates.
        overlap_score: (N,) scores; clipped to [0, 1], NaN becomes 0.
        representative_idx: (K,) indices into ``points``.
        header: the frame's header.
        types: message classes.
    """
    points = np.asarray(points)
    score = np.asarray(overlap_score, dtype=np.float32).reshape(-1)
    if points.ndim != 2 or points.shape[1] < 3 or score.shape[0] != points.shape[0]:
        raise RopnetRosError(
            f'points (N, 3) and overlap_score (N,) must match, got {points.shape} and '
            f'{score.shape}'
        )
    idx = np.asarray(representative_idx, dtype=np.int64).reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() >= points.shape[0]):
        raise RopnetRosError(f'representative_idx out of range [0, {points.shape[0]})')
    score = np.clip(np.nan_to_num(score, nan=0.0), 0.0, 1.0)
    cloud = np.zeros(
        points.shape[0],
        dtype=[
            ('x', np.float32),
            ('y', np.float32),
            ('z', np.float32),
            ('overlap', np.float32),
            ('rgb', np.float32),
            ('representative', np.uint8),
        ],
    )
    cloud['x'], cloud['y'], cloud['z'] = points[:, 0], points[:, 1], points[:, 2]
    cloud['overlap'] = score
    cloud['rgb'] = pack_rgb(overlap_colormap(score))
    cloud['representative'][idx] = 1
    return to_ros_msg(cloud, header, types.PointCloud2, types.PointField)


# ---------------------------------------------------------------------------------------------
# The node's publishing policy
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameOutputs:
    """What ``register_node`` publishes for one tracked frame; None where it publishes nothing.

    Policy (:func:`build_frame_outputs`):
        * OK: the relative transform (parent: the reference cloud's frame), odometry, TF.
        * FIRST / RESET: odometry and TF (the pose is where it was, or identity).
        * PREDICTED: odometry and TF of the predicted pose; no relative transform.
        * covariances: where the tracker has them (a registrar with an information matrix),
          the accumulated pose covariance (:func:`published_pose_covariance`) and the relative
          pose's as the twist's (:func:`published_twist_covariance`), the prediction's
          inflated by the tracker; otherwise the configured ``covariance.*``, divided by the
          fitness with ``covariance.scale_by_quality``, and for PREDICTED frames multiplied by
          :data:`PREDICTED_INFLATION` per predicted frame in a row.
        * INVALID: nothing but the overlap cloud; the pose did not move.
        * the overlap cloud whenever there is a registration (OK, PREDICTED, INVALID).
        * the current frame becomes the reference frame unless the registration was invalid
          (PREDICTED, INVALID) and the tracker did not re-initialise on it.

    Attributes:
        relative: ``geometry_msgs/TransformStamped`` previous <- current (status OK only).
        odometry: ``nav_msgs/Odometry`` (not for an invalid registration without prediction:
            the pose did not move).
        tf: ``geometry_msgs/TransformStamped`` odom -> base, when ``publish_tf``; same frames
            as the odometry; base -> odom (the inverse) with ``frames.invert_tf``.
        pose: ``geometry_msgs/PoseStamped`` of the base in the odometry frame, with the
            odometry (for ``~/path``).
        overlap: ``sensor_msgs/PointCloud2`` coloured by overlap, when ``publish_overlap_cloud``
            and the frame has a registration.
        overlap_error: why the overlap cloud could not be built ('' otherwise); the other
            messages go out regardless.
        reference_frame: ``header.frame_id`` of the reference cloud for the next frame (the
            ``previous_frame`` of the next call).
    """

    relative: Any = None
    odometry: Any = None
    tf: Any = None
    pose: Any = None
    overlap: Any = None
    overlap_error: str = ''
    reference_frame: str = ''

    def messages(self) -> dict[str, Any]:
        """The messages built, in publishing order: name (``relative``, ``odometry``, ``tf``,
        ``overlap``) -> message."""
        named = (
            ('relative', self.relative),
            ('odometry', self.odometry),
            ('tf', self.tf),
            ('overlap', self.overlap),
        )
        return {name: message for name, message in named if message is not None}


def build_frame_outputs(
    result: TrackResult,
    points: np.ndarray,
    stamp: Any,
    cloud_frame: str,
    previous_frame: str,
    settings: NodeSettings,
    types: MessageTypes,
    T_base_sensor: np.ndarray | None = None,
) -> FrameOutputs:
    """The messages ``register_node`` publishes for a tracked frame, all stamped ``stamp``,
    following the policy of :class:`FrameOutputs`.

    Args:
        result: the tracker's result for the frame.
        points: (N, 3) the frame's points given to the tracker (m), for the overlap cloud.
        stamp: the cloud's ``header.stamp`` (a Time of the ``types`` family).
        cloud_frame: the cloud's ``header.frame_id``.
        previous_frame: frame id of the reference cloud ('' for none: the cloud's own).
        settings: the node's parameters (frames, TF, covariances).
        types: message classes.
        T_base_sensor: (4, 4) mounting of the cloud's frame on ``base_frame``: the odometry,
            its twist and TF are the base's (:func:`ropnet_ros.odometry.base_pose`); None is
            the identity (the base is the sensor).
    """
    relative = odometry = tf = pose = None
    if result.status is TrackStatus.OK:
        relative = _relative_message(result, stamp, cloud_frame, previous_frame, types)
    if result.status is not TrackStatus.INVALID:
        odometry, tf, pose = _pose_messages(
            result, stamp, cloud_frame, settings, types, T_base_sensor
        )
    overlap, overlap_error = _overlap_message(result, points, stamp, cloud_frame, settings, types)
    keeps_reference = (
        result.status in (TrackStatus.INVALID, TrackStatus.PREDICTED) and not result.reinitialised
    )
    return FrameOutputs(
        relative=relative,
        odometry=odometry,
        tf=tf,
        pose=pose,
        overlap=overlap,
        overlap_error=overlap_error,
        reference_frame=previous_frame if keeps_reference else cloud_frame,
    )


def _relative_message(
    result: TrackResult, stamp: Any, cloud_frame: str, previous_frame: str, types: MessageTypes
) -> Any:
    """``TransformStamped`` of the (4, 4) ``T_prev_current``: reference frame <- cloud frame."""
    return make_transform_stamped(
        result.T_prev_current,
        make_header(types, stamp, previous_frame or cloud_frame),
        cloud_frame,
        types,
    )


def _pose_messages(
    result: TrackResult,
    stamp: Any,
    cloud_frame: str,
    settings: NodeSettings,
    types: MessageTypes,
    T_base_sensor: np.ndarray | None,
) -> tuple[Any, Any, Any]:
    """The base pose's ``(Odometry, TransformStamped or None, PoseStamped)`` in ``odom_frame``.

    The (4, 4) sensor poses ``T_odom_current`` and ``T_prev_current`` become the base's with the
    (4, 4) mounting ``T_base_sensor`` (None: the identity); the twist is the relative pose's
    over ``dt_s``.
    """
    child_frame = settings.base_frame or cloud_frame
    header = make_header(types, stamp, settings.odom_frame)
    T_odom_base = base_pose(result.T_odom_current, T_base_sensor)
    pose_covariance, twist_covariance = _odometry_covariances(
        result, settings, T_odom_base, T_base_sensor
    )
    odometry = make_odometry(
        T_odom_base,
        header,
        child_frame,
        types,
        twist=twist_from_relative(base_pose(result.T_prev_current, T_base_sensor), result.dt_s),
        pose_covariance=pose_covariance,
        twist_covariance=twist_covariance,
    )
    pose = make_pose_stamped(T_odom_base, header, types)
    tf = _tf_message(T_odom_base, header, stamp, child_frame, settings, types)
    return odometry, tf, pose


def _odometry_covariances(
    result: TrackResult,
    settings: NodeSettings,
    T_odom_base: np.ndarray,
    T_base_sensor: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The odometry's (6, 6) pose and (6, 6) twist covariances: the tracker's where it has
    them, else the configured ones (scaled by quality, inflated when PREDICTED).

    Args:
        result: the tracker's result (status, fitness, covariances, ``dt_s``).
        settings: the configured variances and ``covariance.scale_by_quality``.
        T_odom_base: (4, 4) the published base pose.
        T_base_sensor: (4, 4) the sensor's mounting; None is the identity.
    """
    registration = result.registration
    fitness = (
        registration.fitness
        if registration is not None and settings.scale_covariance_by_quality
        else None
    )
    inflation = 1.0
    if result.status is TrackStatus.PREDICTED:
        fitness, inflation = None, PREDICTED_INFLATION * max(result.predicted_in_row, 1)
    pose_covariance = inflation * covariance_matrix(np.array(settings.pose_variances), fitness)
    twist_covariance = inflation * covariance_matrix(np.array(settings.twist_variances), fitness)
    if result.pose_covariance is not None:
        pose_covariance = published_pose_covariance(
            result.pose_covariance, T_odom_base, T_base_sensor
        )
    if result.relative_covariance is not None and result.dt_s is not None and result.dt_s > 0:
        twist_covariance = published_twist_covariance(
            result.relative_covariance, result.dt_s, T_base_sensor
        )
    return pose_covariance, twist_covariance


def _tf_message(
    T_odom_base: np.ndarray,
    header: Any,
    stamp: Any,
    child_frame: str,
    settings: NodeSettings,
    types: MessageTypes,
) -> Any:
    """TF of the (4, 4) base pose: odom -> base under ``header``, or base -> odom (the inverse)
    with ``frames.invert_tf``; None unless ``publish_tf``."""
    if not settings.publish_tf:
        return None
    if settings.values['frames.invert_tf']:
        return make_transform_stamped(
            np.linalg.inv(T_odom_base),
            make_header(types, stamp, child_frame),
            settings.odom_frame,
            types,
        )
    return make_transform_stamped(T_odom_base, header, child_frame, types)


def _overlap_message(
    result: TrackResult,
    points: np.ndarray,
    stamp: Any,
    cloud_frame: str,
    settings: NodeSettings,
    types: MessageTypes,
) -> tuple[Any, str]:
    """The overlap cloud of the (N, 3) ``points`` and why it failed: ``(PointCloud2, '')``,
    ``(None, error)``, or ``(None, '')`` without a registration or ``publish_overlap_cloud``."""
    registration = result.registration
    if not settings.publish_overlap_cloud or registration is None:
        return None, ''
    try:
        overlap = make_overlap_cloud(
            points,
            registration.overlap_score,
            registration.representative_idx,
            make_header(types, stamp, cloud_frame),
            types,
        )
    except RopnetRosError as err:
        return None, str(err)
    return overlap, ''
