"""In-process tests of register_node's frames: the base pose from tf2 or a parameter, the
path, and deskewing with a per-point time field.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry, Path
from node_harness import (
    Harness,
    cloud_msg,
    pose_of,
    rotation_error_deg,
    scene_frames,
    transform_of,
)
from rclpy.parameter import Parameter
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from ropnet_ros.errors import ParameterError
from ropnet_ros.pointcloud2 import to_ros_msg


class FakeTfBuffer:
    """Stands in for tf2_ros.Buffer: knows ``base_link <- <frame>``; fails ``failures`` times."""

    def __init__(self, transforms: dict[str, np.ndarray], failures: int = 0) -> None:
        self.transforms = transforms
        self.failures = failures
        self.lookups: list[tuple[str, str]] = []

    def lookup_transform(self, target: str, source: str, when: Any) -> TransformStamped:
        self.lookups.append((target, source))
        if self.failures:
            self.failures -= 1
            raise LookupError(f'{target} <- {source} not yet known')
        T = self.transforms[source]
        msg = TransformStamped()
        msg.header.frame_id, msg.child_frame_id = target, source
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        msg.transform.rotation.x, msg.transform.rotation.y = float(q[0]), float(q[1])
        msg.transform.rotation.z, msg.transform.rotation.w = float(q[2]), float(q[3])
        tr = msg.transform.translation
        tr.x, tr.y, tr.z = (float(v) for v in T[:3, 3])
        return msg


class RecordingLogger:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def _record(self, level: str) -> Callable[..., None]:
        return lambda message, **_: self.lines.append((level, message))

    def __getattr__(self, level: str) -> Callable[..., None]:
        return self._record(level)


def test_base_pose_from_tf2_looked_up_per_frame_id(make_harness: Callable[..., Harness]) -> None:
    from ropnet_ros.odometry import parse_extrinsic

    X = parse_extrinsic('0.4 -0.1 0.9 0.0 0.15 0.5')
    buffer = FakeTfBuffer({'lidar': X, 'lidar2': X}, failures=1)
    harness = make_harness(
        parameters={'base_frame': 'base_link', 'path.max_length': 2}, tf_buffer=buffer
    )
    path = harness.listen(harness.node.path_pub.topic_name, Path)
    harness.wait_until(lambda: harness.node.path_pub.get_subscription_count() > 0)
    frames, poses = scene_frames(4)
    for i, (points, frame_id) in enumerate(zip(frames, ['lidar', 'lidar', 'lidar', 'lidar2'])):
        harness.node.process_cloud(cloud_msg(points, 10**9 + i * 10**8, frame_id))
    # A failed lookup is retried; a known frame id is not looked up again.
    assert buffer.lookups == [('base_link', 'lidar')] * 2 + [('base_link', 'lidar2')]
    harness.wait_until(lambda: len(harness.odometry) == 4 and len(path) == 4)
    for odometry, T_sensor in zip(harness.odometry, poses):
        assert odometry.child_frame_id == 'base_link'
        expected = X @ T_sensor @ np.linalg.inv(X)
        np.testing.assert_allclose(pose_of(odometry)[:3, 3], expected[:3, 3], atol=1e-2)
        assert rotation_error_deg(pose_of(odometry), expected) < 0.2
    sent = harness.node._tf_broadcaster.sent
    assert sent[-1].header.frame_id == 'odom' and sent[-1].child_frame_id == 'base_link'
    assert [len(p.poses) for p in path] == [1, 2, 2, 2]
    assert path[-1].header.frame_id == 'odom'
    last = Odometry()
    last.pose.pose = path[-1].poses[-1].pose
    np.testing.assert_allclose(pose_of(last), pose_of(harness.odometry[-1]), atol=1e-9)


def test_sensor_to_base_parameter_and_inverted_tf(make_harness: Callable[..., Harness]) -> None:
    from ropnet_ros.odometry import parse_extrinsic

    text = '0.2 0.0 1.1 0.0 0.0 1.5708'
    X = parse_extrinsic(text)
    harness = make_harness(
        parameters={
            'base_frame': 'base_link',
            'frames.sensor_to_base': text,
            'frames.invert_tf': True,
            'path.max_length': 0,
        }
    )
    assert harness.node._tf_buffer is None  # tf2_ros is not importable here
    frames, poses = scene_frames(3)
    for i, points in enumerate(frames):
        harness.node.process_cloud(cloud_msg(points, 10**9 + i * 10**8))
    harness.wait_until(lambda: len(harness.odometry) == 3)
    expected = X @ poses[-1] @ np.linalg.inv(X)
    np.testing.assert_allclose(pose_of(harness.odometry[-1])[:3, 3], expected[:3, 3], atol=1e-2)
    sent = harness.node._tf_broadcaster.sent[-1]
    assert sent.header.frame_id == 'base_link' and sent.child_frame_id == 'odom'
    np.testing.assert_allclose(
        transform_of(sent), np.linalg.inv(pose_of(harness.odometry[-1])), atol=1e-9
    )
    with pytest.raises(ParameterError, match='sensor_to_base'):
        make_harness(parameters={'frames.sensor_to_base': '1 2 3'})


def timed_cloud_msg(points: np.ndarray, times_ns: np.ndarray, stamp: int) -> PointCloud2:
    arr = np.zeros(points.shape[0], dtype=[('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('t', 'u4')])
    arr['x'], arr['y'], arr['z'] = points.T
    arr['t'] = times_ns
    header = Header(frame_id='lidar')
    header.stamp.sec, header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    return to_ros_msg(arr, header, PointCloud2, PointField)


def test_deskew_with_a_time_field_and_said_once_without(
    make_harness: Callable[..., Harness],
) -> None:
    harness = make_harness()
    logger = RecordingLogger()
    harness.node.get_logger = lambda: logger
    frames, _ = scene_frames(4)
    times_ns = np.linspace(0, 99_000_000, len(frames[0])).astype(np.uint32)
    for i in range(2):
        harness.node.process_cloud(cloud_msg(frames[i], 10**9 + i * 10**8))
    off = [m for level, m in logger.lines if 'deskewing is off' in m]
    assert len(off) == 1 and "'intensity'" in off[0]
    for i in range(2, 4):
        result = harness.node.process_cloud(
            timed_cloud_msg(frames[i], times_ns, 10**9 + i * 10**8)
        )
        assert result.deskewed
    assert [m for _, m in logger.lines if 'deskewing with' in m] == [
        "deskewing with the per-point field 't' (ns, relative to the stamp)"
    ]
    values = {kv.key: kv.value for kv in harness.node.diagnostic_status().values}
    assert values['frames deskewed'] == '2'
    harness.node.set_parameters([Parameter('deskew.enabled', value=False)])
    result = harness.node.process_cloud(timed_cloud_msg(frames[3], times_ns, 2 * 10**9))
    assert not result.deskewed
