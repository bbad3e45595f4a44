"""The node's input stage: decode a ``PointCloud2``, watch the stream, refuse unusable clouds.

:class:`CloudIntake` turns one message into the arrays the tracker takes, or into a counted,
logged and reported fault (a malformed message, a cloud without a usable point, a frame or field
layout change). It holds no ROS objects: the node passes its logger, its statistics and the lock
that guards them, so the same stage can be driven from a test without a node.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ropnet_core.deskew import point_times_s
from ropnet_ros.errors import PointCloud2Error
from ropnet_ros.messages import stamp_to_ns
from ropnet_ros.node_frames import THROTTLE_S, LoggerLike, TimeFieldCache
from ropnet_ros.node_stats import NodeStats, StreamWatch, record_fault
from ropnet_ros.pointcloud2 import CloudArrays, cloud_to_xyz

__all__ = ['CloudIntake', 'DecodedCloud']


@dataclass(frozen=True)
class DecodedCloud:
    """One decoded message.

    Attributes:
        cloud: the usable points (N, 3) float32 and normals (N, 3) or None.
        stamp_ns: ``header.stamp`` in nanoseconds.
        times_s: per-point times (N,) in seconds relative to the stamp, or None (no time field,
            or deskewing off).
    """

    cloud: CloudArrays
    stamp_ns: int
    times_s: np.ndarray | None

    @property
    def points_with_normals(self) -> np.ndarray:
        """(N, 3) points, or (N, 6) points and normals where the message carries normals."""
        if self.cloud.normals is None:
            return self.cloud.points
        return np.concatenate([self.cloud.points, self.cloud.normals], axis=1)


class CloudIntake:
    """Decodes clouds and reports the faults of the input stream.

    Args:
        stats: the node's statistics (counters and the last fault are written here).
        lock: the lock that guards ``stats``.
        logger: returns the logger faults go to (``warning(msg, throttle_duration_sec=...)``),
            asked at each message so that the node's logger can be swapped.
        parameters: returns the node's parameter values now (``deskew.*`` are read).
    """

    def __init__(
        self,
        stats: NodeStats,
        lock: threading.Lock,
        logger: Callable[[], LoggerLike],
        parameters: Callable[[], Mapping[str, Any]],
    ) -> None:
        self._stats = stats
        self._lock = lock
        self._logger = logger
        self._parameters = parameters
        self._stream = StreamWatch()
        self._time_fields = TimeFieldCache()
        self._last_fault_kind = ''

    def forget_time_fields(self) -> None:
        """Look the per-point time field up again (the parameters changed)."""
        self._time_fields.forget()

    def take(self, msg: Any) -> DecodedCloud | None:
        """The message decoded, or None for a malformed message or an unusable cloud (each
        counted, logged and reported)."""
        decoded = self.decode(msg)
        if decoded is None:
            return None
        self.watch(msg)
        if not self.usable(msg, decoded.cloud.points.shape[0]):
            return None
        return decoded

    def decode(self, msg: Any) -> DecodedCloud | None:
        """Points (and normals), stamp and per-point times; None for a malformed message
        (counted and logged, throttled)."""
        try:
            time_field = self._time_fields.get(msg, self._parameters(), self._logger())
            cloud = cloud_to_xyz(
                msg,
                normals=True,
                dtype=np.float32,
                extra=(time_field.name,) if time_field is not None else (),
                remove_zeros=True,
            )
            stamp_ns = stamp_to_ns(msg.header.stamp)
            times_s = (
                point_times_s(cloud.extra[time_field.name], time_field, stamp_ns)
                if time_field is not None
                else None
            )
        # ValueError / OverflowError: a stamp that is no integer (NaN, inf, text).
        except (PointCloud2Error, AttributeError, TypeError, ValueError, OverflowError) as err:
            with self._lock:
                self._stats.malformed += 1
            self._logger().warning(
                f'malformed PointCloud2 ignored: {err}', throttle_duration_sec=THROTTLE_S
            )
            return None
        return DecodedCloud(cloud, stamp_ns, times_s)

    def fault(self, kind: str, fault: str) -> None:
        """Log a fault of the input stream and report it in the diagnostics; a fault of another
        kind than the last one is always logged, repeats are throttled."""
        with self._lock:
            record_fault(self._stats, fault)
            repeated, self._last_fault_kind = kind == self._last_fault_kind, kind
        if repeated:
            self._logger().warning(fault, throttle_duration_sec=THROTTLE_S)
        else:
            self._logger().warning(fault)

    def watch(self, msg: Any) -> None:
        """Report a change of the cloud frame or of the field layout (each is logged)."""
        for change in self._stream.changes(msg):
            with self._lock:
                record_fault(self._stats, change)
            # Not throttled: a layout or frame change is rare and each one matters.
            self._logger().warning(change)
        with self._lock:
            self._stats.cloud_frame = self._stream.frame_id or ''
            self._stats.field_layout = self._stream.layout or ''

    def usable(self, msg: Any, num_points: int) -> bool:
        """False (counted, logged, reported) for a cloud without one usable point."""
        if num_points > 0:
            return True
        total = int(msg.height) * int(msg.width)
        with self._lock:
            self._stats.rejected += 1
        self.fault(
            'empty' if total == 0 else 'unusable',
            'empty cloud refused (0 points)'
            if total == 0
            else f'cloud refused: none of its {total} points is usable (non-finite, or at the '
            'origin: a beam without a return)',
        )
        return False
