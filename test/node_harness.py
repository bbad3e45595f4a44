"""The in-process harness of the register_node tests: a node under test beside a probe node
that records what it publishes, a recording TF broadcaster, and the clouds, poses and
registrations those tests feed it. Imported as a plain module, like ``icp_double``; the
``context`` and ``make_harness`` fixtures are in ``conftest``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from icp_double import Registration, make_transform, scene_in_sensor, synthetic_scene
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from ropnet_ros.pointcloud2 import to_ros_msg
from ropnet_ros.register_node import RegisterNode

TIMEOUT_S = 10.0
STEPS = [
    make_transform((0.5, -0.3, 2.0), (0.15, 0.05, 0.0)),
    make_transform((0.0, 0.4, -1.5), (0.12, -0.04, 0.02)),
    make_transform((0.2, 0.0, 1.0), (0.10, 0.08, -0.01)),
]


class RecordingBroadcaster:
    """Stands in for tf2_ros.TransformBroadcaster."""

    def __init__(self) -> None:
        self.sent: list[TransformStamped] = []

    def sendTransform(self, transform: TransformStamped) -> None:
        self.sent.append(transform)


class Harness:
    """A node under test, a probe node and an executor spinning both."""

    def __init__(self, context: Context, node: RegisterNode) -> None:
        self.node = node
        self.probe = Node('probe', context=context, namespace=node.get_namespace())
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(node)
        self.executor.add_node(self.probe)
        self.relative: list[TransformStamped] = self.listen(
            node.relative_pub.topic_name, TransformStamped
        )
        self.odometry: list[Odometry] = self.listen(node.odometry_pub.topic_name, Odometry)
        self.overlap: list[PointCloud2] = self.listen(node.overlap_pub.topic_name, PointCloud2)
        self.diagnostics: list[DiagnosticArray] = self.listen('/diagnostics', DiagnosticArray)
        self.wait_until(
            lambda: all(
                p.get_subscription_count() > 0
                for p in (
                    node.relative_pub,
                    node.odometry_pub,
                    node.overlap_pub,
                    node.diagnostics_pub,
                )
            )
        )

    def listen(self, topic: str, msg_type: type) -> list[Any]:
        received: list[Any] = []
        self.probe.create_subscription(msg_type, topic, received.append, 10)
        return received

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < deadline, 'timed out waiting'
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, duration_s: float) -> None:
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        self.executor.shutdown()
        self.probe.destroy_node()
        self.node.destroy_node()


def cloud_msg(points: np.ndarray, stamp_ns: int, frame_id: str = 'lidar') -> PointCloud2:
    arr = np.zeros(
        points.shape[0], dtype=[('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('intensity', 'f4')]
    )
    arr['x'], arr['y'], arr['z'] = points.T
    header = Header(frame_id=frame_id)
    header.stamp.sec, header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return to_ros_msg(arr, header, PointCloud2, PointField)


def scene_frames(count: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Sensor clouds along the poses ``I, S0, S0 S1, ...`` and those poses."""
    scene = synthetic_scene(2000)
    poses = [np.eye(4)]
    for step in STEPS[: count - 1]:
        poses.append(poses[-1] @ step)
    return [scene_in_sensor(scene, pose) for pose in poses], poses


def pose_of(odometry: Odometry) -> np.ndarray:
    p, q = odometry.pose.pose.position, odometry.pose.pose.orientation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def transform_of(msg: TransformStamped) -> np.ndarray:
    tr, q = msg.transform.translation, msg.transform.rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [tr.x, tr.y, tr.z]
    return T


def rotation_error_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).magnitude()))


def stamp_ns(msg: Any) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def invalid() -> Registration:
    return Registration(
        T_target_source=make_transform((0, 0, 40), (3, 0, 0)),
        overlap_score=np.zeros(4, np.float32),
        representative_idx=np.arange(2),
        fitness=0.01,
        inlier_rmse=1.0,
        valid=False,
        reason='fitness 0.01 < 0.3',
    )


def valid(T: np.ndarray) -> Registration:
    return Registration(
        T_target_source=T,
        overlap_score=np.full(4, 0.5, np.float32),
        representative_idx=np.arange(2),
        fitness=0.8,
        inlier_rmse=0.01,
    )
