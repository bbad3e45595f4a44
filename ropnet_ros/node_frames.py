"""ROS-free frame handling of ``register_node``: the sensor's extrinsic and the time field.

:class:`SensorExtrinsic` keeps ``T_base_sensor`` of the clouds' frame, asking tf2 (through a
lookup the node hands in) once per frame id and falling back to ``frames.sensor_to_base``;
:class:`TimeFieldCache` finds a cloud layout's per-point time field for deskewing. Both log
through the node's logger; nothing here imports ROS.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np

from ropnet_core.deskew import TimeField, guess_time_field
from ropnet_ros.odometry import parse_extrinsic
from ropnet_ros.params import NodeSettings
from ropnet_ros.pointcloud2 import field_names

__all__ = [
    'THROTTLE_S',
    'LoggerLike',
    'SensorExtrinsic',
    'TimeFieldCache',
    'TransformBroadcasterLike',
    'TransformLookupLike',
    'transform_to_matrix',
]

THROTTLE_S = 5.0
"""Seconds between repeats of a throttled log message."""


class TransformBroadcasterLike(Protocol):
    """``tf2_ros.TransformBroadcaster`` or a test double."""

    def sendTransform(self, transform: Any) -> None:
        """Broadcast one ``geometry_msgs/TransformStamped``."""
        ...


class TransformLookupLike(Protocol):
    """``tf2_ros.Buffer`` or a test double."""

    def lookup_transform(self, target_frame: str, source_frame: str, time: Any) -> Any:
        """The ``TransformStamped`` mapping ``source_frame`` points into ``target_frame``."""
        ...


class LoggerLike(Protocol):
    """The node's logger (``rclpy``'s ``RcutilsLogger``) or a test double."""

    def info(self, message: str, **kwargs: Any) -> Any:
        """Log at info level."""
        ...

    def warning(self, message: str, **kwargs: Any) -> Any:
        """Log at warning level (``throttle_duration_sec``)."""
        ...


def transform_to_matrix(transform: Any) -> np.ndarray:
    """(4, 4) float64 of a ``geometry_msgs/Transform`` (translation m, unit quaternion)."""
    from scipy.spatial.transform import Rotation

    q = transform.rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = (transform.translation.x, transform.translation.y, transform.translation.z)
    return T


class SensorExtrinsic:
    """``T_base_sensor`` of the clouds' frame, looked up once per frame id."""

    def __init__(self) -> None:
        self._frame: str | None = None
        self._T: np.ndarray | None = None

    def forget(self) -> None:
        """Look the extrinsic up again at the next cloud (the frames' parameters changed)."""
        self._frame = None

    def get(
        self,
        settings: NodeSettings,
        cloud_frame: str,
        lookup: Callable[[str, str], Any] | None,
        logger: LoggerLike,
    ) -> np.ndarray | None:
        """``T_base_sensor`` of ``cloud_frame``, or None when the base is the cloud's frame.

        Args:
            settings: the node's parameters (``base_frame``, ``frames.sensor_to_base``).
            cloud_frame: the cloud's ``header.frame_id``.
            lookup: ``(base, cloud_frame) -> TransformStamped`` from tf2; None without tf2.
            logger: where the lookup's success or failure is logged.

        Until a lookup succeeds, and without tf2, ``frames.sensor_to_base`` is used.
        """
        base = settings.base_frame
        if not base or base.lstrip('/') == cloud_frame.lstrip('/'):
            return None
        if self._frame == cloud_frame:
            return self._T
        fallback = parse_extrinsic(settings.values['frames.sensor_to_base'])
        if lookup is None:
            self._frame, self._T = cloud_frame, fallback
            return fallback
        try:
            stamped = lookup(base, cloud_frame)
        except Exception as err:  # noqa: BLE001 (tf2's lookup errors have no common base here)
            logger.warning(
                f'no transform {base} <- {cloud_frame} from tf2 yet ({err}); using '
                f'frames.sensor_to_base {settings.values["frames.sensor_to_base"]!r}',
                throttle_duration_sec=THROTTLE_S,
            )
            return fallback
        self._frame = cloud_frame
        self._T = transform_to_matrix(stamped.transform)
        logger.info(f'sensor extrinsic {base} <- {cloud_frame} from tf2')
        return self._T


class TimeFieldCache:
    """The per-point time field of the clouds, found again (and logged once) whenever the
    message's fields or the ``deskew.*`` parameters change."""

    def __init__(self) -> None:
        self._key: tuple[tuple[str, ...], str, str, str] | None = None
        self._field: TimeField | None = None

    def forget(self) -> None:
        """Find the field again at the next cloud (the parameters changed)."""
        self._key = None

    def get(self, msg: Any, values: Mapping[str, Any], logger: LoggerLike) -> TimeField | None:
        """The cloud's per-point time field, or None (no such field, or deskewing off).

        Args:
            msg: a ``sensor_msgs/PointCloud2`` (rclpy or rosbags).
            values: the node's dotted parameters.
            logger: where a newly found field (or its absence) is logged.
        """
        if not values['deskew.enabled']:
            return None
        names = tuple(field_names(msg))
        key = (
            names,
            values['deskew.time_field'],
            values['deskew.time_unit'],
            values['deskew.time_base'],
        )
        if key == self._key:
            return self._field
        self._key = key
        self._field = guess_time_field(names, *key[1:])
        if self._field is None:
            wanted = values['deskew.time_field'] or 't, time, timestamp or offset_time'
            logger.info(
                f'deskewing is off: the clouds have no per-point time field ({wanted}); '
                f'fields: {list(names)}'
            )
        else:
            field = self._field
            logger.info(
                f'deskewing with the per-point field {field.name!r} '
                f'({field.unit}, {field.base} to the stamp)'
            )
        return self._field
