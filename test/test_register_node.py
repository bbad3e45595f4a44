"""In-process tests of register_node: real rclpy publishers, subscriptions and a service.

The node gets an ICP (or scripted) registrar and, where TF matters, a recording broadcaster, so
no network is loaded. Every test runs in its own namespace on a private context and domain
(the harness: ``node_harness``). The parameters and entry point are tested in
``test_register_node_parameters``, frames, the path and deskewing in
``test_register_node_frames``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from icp_double import IcpRegistrar, Registration, ScriptedRegistrar, make_transform
from node_harness import (
    STEPS,
    Harness,
    RecordingBroadcaster,
    cloud_msg,
    invalid,
    pose_of,
    rotation_error_deg,
    scene_frames,
    stamp_ns,
    transform_of,
    valid,
)
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from ropnet_ros.messages import se3_log
from ropnet_ros.odometry import TrackStatus
from ropnet_ros.pointcloud2 import cloud_to_structured, to_ros_msg
from ropnet_ros.register_node import RegisterNode


class SlowRegistrar(IcpRegistrar):
    """ICP that takes at least ``delay_s`` per registration, to provoke drops."""

    def __init__(self, delay_s: float) -> None:
        super().__init__()
        self.delay_s = delay_s

    def register(self, source: Any, target: Any, initial: Any = None) -> Registration:
        time.sleep(self.delay_s)
        return super().register(source, target, initial)


def test_relative_transform_odometry_and_tf(make_harness: Callable[..., Harness]) -> None:
    harness = make_harness(parameters={'covariance.position_m2': 4e-4})
    frames, poses = scene_frames(4)
    stamps = [10 * 10**9 + i * 10**8 for i in range(4)]
    statuses = [harness.node.process_cloud(cloud_msg(f, s)).status for f, s in zip(frames, stamps)]
    assert statuses == [TrackStatus.FIRST] + [TrackStatus.OK] * 3
    harness.wait_until(lambda: len(harness.odometry) == 4 and len(harness.relative) == 3)

    for msg, step in zip(harness.relative, STEPS):
        np.testing.assert_allclose(transform_of(msg)[:3, 3], step[:3, 3], atol=5e-3)
        assert rotation_error_deg(transform_of(msg), step) < 0.1
        assert msg.header.frame_id == 'lidar' and msg.child_frame_id == 'lidar'
    assert [stamp_ns(m) for m in harness.relative] == stamps[1:]
    assert [stamp_ns(m) for m in harness.odometry] == stamps

    first, last = harness.odometry[0], harness.odometry[-1]
    np.testing.assert_array_equal(pose_of(first), np.eye(4))
    np.testing.assert_allclose(pose_of(last)[:3, 3], poses[-1][:3, 3], atol=1e-2)
    assert rotation_error_deg(pose_of(last), poses[-1]) < 0.2
    assert last.header.frame_id == 'odom' and last.child_frame_id == 'lidar'
    twist = last.twist.twist
    np.testing.assert_allclose(
        [
            twist.linear.x,
            twist.linear.y,
            twist.linear.z,
            twist.angular.x,
            twist.angular.y,
            twist.angular.z,
        ],
        se3_log(STEPS[2]) / 0.1,
        atol=0.06,
    )
    pose_cov = np.asarray(last.pose.covariance).reshape(6, 6)
    fitness = harness.node.stats.fitness
    assert pose_cov[0, 0] == pytest.approx(4e-4 / fitness)
    assert np.all(np.diag(np.asarray(first.twist.covariance).reshape(6, 6)) > 0)

    sent = harness.node._tf_broadcaster.sent
    assert len(sent) == 4
    assert sent[-1].header.frame_id == 'odom' and sent[-1].child_frame_id == 'lidar'
    np.testing.assert_allclose(transform_of(sent[-1]), pose_of(last), atol=1e-9)
    assert stamp_ns(sent[-1]) == stamps[-1]


def test_overlap_cloud_fields_and_ranges(make_harness: Callable[..., Harness]) -> None:
    harness = make_harness()
    frames, _ = scene_frames(2)
    for i, points in enumerate(frames):
        harness.node.process_cloud(cloud_msg(points, 5 * 10**9 + i))
    harness.wait_until(lambda: len(harness.overlap) == 1)
    msg = harness.overlap[0]
    assert msg.header.frame_id == 'lidar' and stamp_ns(msg) == 5 * 10**9 + 1
    cloud = cloud_to_structured(msg)
    assert cloud.dtype.names == ('x', 'y', 'z', 'overlap', 'rgb', 'representative')
    assert cloud.shape == (frames[1].shape[0],)
    np.testing.assert_allclose(cloud['x'], frames[1][:, 0].astype(np.float32))
    assert cloud['overlap'].min() >= 0.0 and cloud['overlap'].max() <= 1.0
    assert cloud['overlap'].mean() > 0.5  # the frames overlap almost fully
    assert int(cloud['representative'].sum()) == IcpRegistrar().num_representative
    assert set(np.unique(cloud['representative'])) == {0, 1}


def test_subscription_keeps_newest_and_counts_drops(make_harness: Callable[..., Harness]) -> None:
    harness = make_harness(
        SlowRegistrar(delay_s=0.3), parameters={'qos.reliability': 'reliable', 'qos.depth': 10}
    )
    node = harness.node
    publisher = harness.probe.create_publisher(
        PointCloud2,
        node.subscription.topic_name,
        QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
    )
    harness.wait_until(lambda: publisher.get_subscription_count() > 0)
    frames, _ = scene_frames(2)
    stamps = [20 * 10**9 + i * 10**7 for i in range(6)]
    publisher.publish(cloud_msg(frames[0], stamps[0]))
    harness.wait_until(lambda: node.stats.processed == 1)
    for s in stamps[1:]:
        publisher.publish(cloud_msg(frames[1], s))

    def settled() -> bool:
        stats = node.stats
        return stats.received == 6 and stats.processed + stats.dropped == 6

    harness.wait_until(settled)
    harness.wait_until(lambda: len(harness.odometry) == node.stats.processed)
    assert node.stats.dropped >= 2
    # The newest frame is always processed last: no backlog of stale frames.
    assert stamp_ns(harness.odometry[-1]) == stamps[-1]
    assert node.input_rate_hz() > 0


def test_reset_service(make_harness: Callable[..., Harness]) -> None:
    step = make_transform((0, 0, 5), (0.5, 0, 0))
    registrar = ScriptedRegistrar([valid(step), valid(step), valid(step)])
    harness = make_harness(registrar, parameters={'tracking.reset_restarts_pose': True})
    points = np.random.default_rng(0).normal(size=(4, 3))
    for i in range(2):
        harness.node.process_cloud(cloud_msg(points, 10**9 * (i + 1)))
    client = harness.probe.create_client(
        Trigger, f'{harness.node.get_fully_qualified_name()}/reset'
    )
    harness.wait_until(client.service_is_ready)
    future = client.call_async(Trigger.Request())
    harness.wait_until(future.done)
    assert future.result().success
    assert 'restarts at identity' in future.result().message
    result = harness.node.process_cloud(cloud_msg(points, 3 * 10**9))
    assert result.status is TrackStatus.RESET
    after = harness.node.process_cloud(cloud_msg(points, 4 * 10**9))
    harness.wait_until(lambda: len(harness.odometry) == 4)
    np.testing.assert_allclose(pose_of(harness.odometry[1]), step, atol=1e-9)
    np.testing.assert_allclose(pose_of(harness.odometry[2]), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(pose_of(harness.odometry[3]), step, atol=1e-9)
    assert after.status is TrackStatus.OK
    assert harness.node.stats.resets == 1
    assert len(harness.relative) == 2  # none for the reset frame


def test_backwards_stamp_resets_and_pose_continues(make_harness: Callable[..., Harness]) -> None:
    step = make_transform((0, 0, 5), (0.5, 0, 0))
    harness = make_harness(ScriptedRegistrar([valid(step), valid(step)]))
    points = np.random.default_rng(1).normal(size=(4, 3))
    for s in (100, 101, 50, 51):
        harness.node.process_cloud(cloud_msg(points, s * 10**9))
    harness.wait_until(lambda: len(harness.odometry) == 4)
    assert harness.node.stats.resets == 1 and harness.node.stats.last_status == 'ok'
    np.testing.assert_allclose(pose_of(harness.odometry[2]), step, atol=1e-9)
    np.testing.assert_allclose(pose_of(harness.odometry[3]), step @ step, atol=1e-9)
    assert stamp_ns(harness.odometry[2]) == 50 * 10**9


def test_invalid_registration_publishes_the_predicted_pose(
    make_harness: Callable[..., Harness],
) -> None:
    step = make_transform((0, 0, 5), (0.5, 0, 0))
    harness = make_harness(ScriptedRegistrar([valid(step), invalid(), valid(step)]))
    points = np.random.default_rng(2).normal(size=(4, 3))
    results = [harness.node.process_cloud(cloud_msg(points, s * 10**9)) for s in (1, 2, 3, 4)]
    assert [r.status for r in results] == [
        TrackStatus.FIRST,
        TrackStatus.OK,
        TrackStatus.PREDICTED,
        TrackStatus.OK,
    ]
    harness.wait_until(lambda: len(harness.odometry) == 4 and len(harness.overlap) == 3)
    assert [stamp_ns(m) for m in harness.odometry] == [s * 10**9 for s in (1, 2, 3, 4)]
    # The invalid frame's pose is predicted at the last velocity, its covariance inflated; the
    # next frame registers onto the last good one (step) and lands where it should.
    np.testing.assert_allclose(pose_of(harness.odometry[2]), step @ step, atol=1e-9)
    predicted_cov = np.asarray(harness.odometry[2].pose.covariance).reshape(6, 6)
    registered_cov = np.asarray(harness.odometry[1].pose.covariance).reshape(6, 6)
    assert np.all(np.diag(predicted_cov) > 10 * np.diag(registered_cov))
    np.testing.assert_allclose(pose_of(harness.odometry[-1]), step @ step, atol=1e-9)
    assert len(harness.relative) == 2
    assert harness.node.stats.invalid == 1 and harness.node.stats.predicted == 1
    # Wait for this call's message: on a slow machine the periodic timer may have published
    # one before the frames above were processed.
    published = len(harness.diagnostics)
    harness.node.publish_diagnostics()
    harness.wait_until(lambda: len(harness.diagnostics) > published)
    values = {kv.key: kv.value for kv in harness.diagnostics[-1].status[0].values}
    assert values['invalid registrations'] == '1' and values['predicted frames'] == '1'
    assert values['predicted in a row'] == '0'


def test_malformed_message_counted_nothing_published(make_harness: Callable[..., Harness]) -> None:
    harness = make_harness()
    points = np.random.default_rng(3).normal(size=(30, 3))
    truncated = cloud_msg(points, 10**9)
    truncated.data = truncated.data[:-1]
    no_z = cloud_msg(points, 2 * 10**9)
    no_z.fields = [f for f in no_z.fields if f.name != 'z']
    assert harness.node.process_cloud(truncated) is None
    assert harness.node.process_cloud(no_z) is None
    too_few = cloud_msg(points[:2], 3 * 10**9)
    assert harness.node.process_cloud(too_few) is None
    harness.spin_for(0.3)
    assert harness.node.stats.malformed == 2 and harness.node.stats.rejected == 1
    assert not harness.odometry and not harness.relative and not harness.overlap
    assert harness.node.process_cloud(cloud_msg(points, 4 * 10**9)).status is TrackStatus.FIRST

    # Wait for this call's message: on a slow machine the periodic timer may have published
    # one before the frames above were processed.
    published = len(harness.diagnostics)
    harness.node.publish_diagnostics()
    harness.wait_until(lambda: len(harness.diagnostics) > published)
    status = harness.diagnostics[-1].status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert values['malformed messages'] == '2' and values['refused clouds'] == '1'
    assert values['points in'] == '30' and values['frames dropped'] == '0'
    assert values['refined from motion prior'] == '0'
    for key in (
        'input rate (Hz)',
        'latency (s)',
        'points used',
        'fitness',
        'resets',
        'invalid registrations',
    ):
        assert key in values
    assert status.level == DiagnosticStatus.OK


def test_malformed_message_through_subscription(make_harness: Callable[..., Harness]) -> None:
    harness = make_harness(parameters={'qos.reliability': 'reliable'})
    publisher = harness.probe.create_publisher(
        PointCloud2, harness.node.subscription.topic_name, 10
    )
    harness.wait_until(lambda: publisher.get_subscription_count() > 0)
    bad = cloud_msg(np.zeros((5, 3)), 10**9)
    bad.fields[0].datatype = 42
    publisher.publish(bad)
    harness.wait_until(lambda: harness.node.stats.malformed == 1)
    assert harness.node.stats.processed == 0 and not harness.odometry


def test_tf_switch_and_missing_tf2_ros(make_harness: Callable[..., Harness]) -> None:
    harness = make_harness()
    points = np.random.default_rng(5).normal(size=(30, 3))
    harness.node.process_cloud(cloud_msg(points, 10**9))
    harness.node.set_parameters([Parameter('publish_tf', value=False)])
    harness.node.process_cloud(cloud_msg(points, 2 * 10**9))
    assert len(harness.node._tf_broadcaster.sent) == 1

    try:
        import tf2_ros  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip('tf2_ros is importable here; the fallback path is not reachable')
    fallback = make_harness(tf_broadcaster=None)
    assert fallback.node._tf_broadcaster is None and fallback.node._tf_unavailable_warned
    fallback.node.process_cloud(cloud_msg(points, 10**9))
    fallback.wait_until(lambda: len(fallback.odometry) == 1)


def test_worker_survives_unexpected_error(make_harness: Callable[..., Harness]) -> None:
    class Broken(IcpRegistrar):
        def register(self, source: Any, target: Any, initial: Any = None) -> Registration:
            raise RuntimeError('boom')

    harness = make_harness(Broken(), parameters={'qos.reliability': 'reliable'})
    publisher = harness.probe.create_publisher(
        PointCloud2, harness.node.subscription.topic_name, 10
    )
    harness.wait_until(lambda: publisher.get_subscription_count() > 0)
    points = np.random.default_rng(6).normal(size=(30, 3))
    publisher.publish(cloud_msg(points, 10**9))
    harness.wait_until(lambda: harness.node.stats.processed == 1)
    publisher.publish(cloud_msg(points, 2 * 10**9))
    harness.wait_until(lambda: harness.node.stats.received == 2)
    harness.spin_for(0.2)
    assert harness.node._worker is not None and harness.node._worker.is_alive()


def test_destroy_stops_worker(context: Context) -> None:
    node = RegisterNode(
        IcpRegistrar(),
        context=context,
        namespace='/destroy',
        tf_broadcaster=RecordingBroadcaster(),
    )
    worker = node._worker
    assert worker is not None and worker.is_alive()
    node.destroy_node()
    assert not worker.is_alive()


def test_normals_in_the_message_reach_the_registrar(make_harness: Callable[..., Harness]) -> None:
    registrar = ScriptedRegistrar([valid(np.eye(4))])
    harness = make_harness(registrar)
    arr = np.zeros(
        4, dtype=[(n, 'f4') for n in ('x', 'y', 'z', 'normal_x', 'normal_y', 'normal_z')]
    )
    arr['x'] = np.arange(1, 5)  # (0, 0, 0) would be dropped: a beam without a return
    arr['normal_z'] = 1.0
    for i in range(2):
        header = Header(frame_id='lidar')
        header.stamp.sec = i + 1
        harness.node.process_cloud(to_ros_msg(arr, header, PointCloud2, PointField))
    source, target = registrar.calls[0]
    assert source.shape == (4, 6) and target.shape == (4, 6)
    np.testing.assert_array_equal(source[:, 5], 1.0)
