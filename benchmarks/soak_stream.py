"""The live stream of the real-time soak: simulated sweeps published on the node's topic at a
rate, the odometry and relative transforms it answers with, and the warnings and errors it logs.

Used by ``soak_realtime.py`` and ``soak_faults.py``.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import numpy as np
from rclpy.context import Context
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from ropnet_ros.pointcloud2 import to_ros_msg
from ropnet_ros.register_node import RegisterNode

RECOVERY_TIMEOUT_S = 60.0
"""Longest wait for a good sweep to register after a fault."""


class LogRecorder:
    """Keeps the warnings and errors a node publishes on ``/rosout`` (bounded).

    Listening is the user's view (``rqt_console``) and leaves the node's logger as it is: rclpy
    keys throttling and severity checks by the calling line, which a wrapper would share.
    """

    def __init__(self, probe: Any, node_name: str) -> None:
        from rcl_interfaces.msg import Log

        self.node_name, self.warn_level = node_name, Log.WARN
        self.names = {Log.WARN: 'warning', Log.ERROR: 'error', Log.FATAL: 'fatal'}
        self.lines: collections.deque[tuple[str, str]] = collections.deque(maxlen=2000)
        self.counts: dict[str, int] = {}
        self.emitted = 0
        """Warnings and errors so far (the index into the stream of ``lines``)."""
        probe.create_subscription(Log, '/rosout', self._on_log, 100)

    def _on_log(self, msg: Any) -> None:
        if msg.name != self.node_name or msg.level < self.warn_level:
            return
        level = self.names.get(msg.level, str(msg.level))
        self.counts[level] = self.counts.get(level, 0) + 1
        self.emitted += 1
        self.lines.append((level, msg.msg))

    def since(self, emitted: int) -> list[str]:
        """Warnings and errors logged after ``emitted`` of them had been (waits 0.3 s for the
        last ones to arrive)."""
        time.sleep(0.3)
        new = self.emitted - emitted
        if not new:
            return []
        return [f'[{level}] {message}' for level, message in list(self.lines)[-new:]]


def street_sweeps(count: int) -> list[np.ndarray]:
    """``count`` simulated sweeps of the street (float32, sensor frame, m), at 10 Hz."""
    from ropnet_ros.scenes import make_scenario
    from ropnet_ros.simulate import simulate_frames

    scenario = make_scenario('street', seed=0, duration_s=count / 10.0 + 1.0)
    return [f.points.astype(np.float32) for f in simulate_frames(scenario, count, seed=0)]


def sweep_message(
    points: np.ndarray, stamp_ns: int, frame_id: str = 'lidar', layout: str = 'xyzi'
) -> PointCloud2:
    """A fresh PointCloud2 of a sweep: ``xyzi`` (float32 x, y, z, intensity) or ``ring64``
    (uint16 ring, float64 x, y, z, float32 intensity)."""
    if layout == 'xyzi':
        dtype = [('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('intensity', 'f4')]
    else:
        dtype = [('ring', 'u2'), ('x', 'f8'), ('y', 'f8'), ('z', 'f8'), ('intensity', 'f4')]
    cloud = np.zeros(len(points), dtype=dtype)
    cloud['x'], cloud['y'], cloud['z'] = points[:, :3].T
    cloud['intensity'] = 0.5
    header = Header(frame_id=frame_id)
    header.stamp.sec, header.stamp.nanosec = divmod(int(stamp_ns), 10**9)
    return to_ros_msg(cloud, header, PointCloud2, PointField)


def status_record(status: Any) -> dict[str, Any]:
    """A DiagnosticStatus as the report keeps it."""
    values = {kv.key: kv.value for kv in status.values}
    level = status.level[0] if isinstance(status.level, bytes) else int(status.level)
    return {
        'level': ('OK', 'WARN', 'ERROR', 'STALE')[level],
        'message': status.message,
        'last fault': values.get('last fault', ''),
        'registrar': values.get('registrar', ''),
    }


class Stream:
    """Publishes sweeps on the node's topic at a rate and follows what the node makes of them.

    Args:
        node: the node under test (threaded).
        probe: a node on the same context that publishes and listens.
        sweeps: the sweeps, played forwards then backwards.
        rate_hz: publishing rate.
        capacity: frames whose publish time and latency are kept.
    """

    def __init__(
        self,
        node: RegisterNode,
        probe: Any,
        sweeps: list[np.ndarray],
        rate_hz: float,
        capacity: int,
    ) -> None:
        from geometry_msgs.msg import TransformStamped
        from nav_msgs.msg import Odometry
        from rclpy.qos import qos_profile_sensor_data

        self.node, self.sweeps, self.period_s = node, sweeps, 1.0 / rate_hz
        self.order = list(range(len(sweeps))) + list(range(len(sweeps) - 2, 0, -1))
        self.publisher = probe.create_publisher(
            PointCloud2, node.subscription.topic_name, qos_profile_sensor_data
        )
        self.base_ns = 10**18
        self.period_ns = round(1e9 / rate_hz)
        self.published_at = np.full(capacity, np.nan)
        self.latency_s = np.full(capacity, np.nan)
        self.count = 0
        """Frames published by :meth:`publish_good` (their index)."""
        self.published = 0
        self.relative = 0
        self.frame_id, self.layout = 'lidar', 'xyzi'
        self.scene_index = 0
        self.stamp_ns = self.base_ns
        probe.create_subscription(Odometry, node.odometry_pub.topic_name, self._on_odometry, 50)
        probe.create_subscription(
            TransformStamped, node.relative_pub.topic_name, self._on_relative, 50
        )

    def _on_odometry(self, msg: Any) -> None:
        index = (msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec - self.base_ns) // (
            self.period_ns
        )
        if 0 <= index < len(self.latency_s) and np.isnan(self.latency_s[index]):
            self.latency_s[index] = time.monotonic() - self.published_at[index]

    def _on_relative(self, msg: Any) -> None:
        self.relative += 1

    def next_sweep(self) -> np.ndarray:
        sweep = self.sweeps[self.order[self.scene_index % len(self.order)]]
        self.scene_index += 1
        return sweep

    def publish(self, msg: PointCloud2) -> None:
        self.publisher.publish(msg)
        self.published += 1

    def publish_good(self) -> None:
        """The next sweep, stamped one period after the last one."""
        msg = sweep_message(self.next_sweep(), self.stamp_ns, self.frame_id, self.layout)
        index = (self.stamp_ns - self.base_ns) // self.period_ns
        if 0 <= index < len(self.published_at):
            self.published_at[index] = time.monotonic()
        self.publish(msg)
        self.stamp_ns += self.period_ns
        self.count += 1

    def settled(self) -> bool:
        """Every message received has been processed, refused or dropped."""
        s = self.node.stats
        return s.processed + s.malformed + s.rejected + s.dropped == s.received

    def wait_idle(self, timeout_s: float = RECOVERY_TIMEOUT_S) -> bool:
        """Wait until every published message arrived (or none arrived for a second: lost on
        the way, best effort) and the node has dealt with all of them."""
        deadline = time.monotonic() + timeout_s
        received, since = -1, time.monotonic()
        while time.monotonic() < deadline:
            now, count = time.monotonic(), self.node.stats.received
            if count != received:
                received, since = count, now
            arrived = count == self.published or now - since > 1.0
            if arrived and self.settled():
                return True
            time.sleep(0.005)
        return False

    def wait_for_subscriber(self, timeout_s: float = 10.0) -> None:
        """Wait (at most ``timeout_s``) until the node's subscription has matched the
        publisher, so that the first sweeps are not published into the void."""
        deadline = time.monotonic() + timeout_s
        while self.publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)


def spin_in_thread(nodes: list[Any], context: Context) -> tuple[Any, threading.Thread]:
    """An executor spinning ``nodes`` in a daemon thread."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=context)
    for node in nodes:
        executor.add_node(node)
    thread = threading.Thread(target=executor.spin, name='soak_executor', daemon=True)
    thread.start()
    return executor, thread


def latency_window(stream: Stream, since_s: float, until_s: float) -> dict[str, float]:
    """Median and p95 latency (ms) of the frames published in ``[since_s, until_s)`` after the
    first one, and how many of them produced an odometry."""
    times = stream.published_at[: stream.count] - stream.published_at[0]
    inside = (times >= since_s) & (times < until_s)
    latency = stream.latency_s[: stream.count][inside]
    measured = latency[np.isfinite(latency)] * 1e3
    if not len(measured):
        return {'frames_published': int(inside.sum()), 'frames_with_odometry': 0}
    return {
        'frames_published': int(inside.sum()),
        'frames_with_odometry': len(measured),
        'median_ms': float(np.median(measured)),
        'p95_ms': float(np.percentile(measured, 95)),
    }
