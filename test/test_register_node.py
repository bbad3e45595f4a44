"""In-process tests of register_node: real rclpy publishers, subscriptions and a service.

The node gets an ICP (or scripted) registrar and, where TF matters, a recording broadcaster, so
no network is loaded. Every test runs in its own namespace on a private context and domain.
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import TransformStamped
from icp_double import (
    IcpRegistrar,
    Registration,
    ScriptedRegistrar,
    make_transform,
    scene_in_sensor,
    synthetic_scene,
)
from nav_msgs.msg import Odometry, Path
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from ropnet_ros.errors import ParameterError
from ropnet_ros.messages import se3_log
from ropnet_ros.odometry import TrackStatus
from ropnet_ros.params import (
    PARAMETERS,
    REGISTRAR_PARAMETERS,
    NodeSettings,
    nested_defaults,
    registrar_config_kwargs,
)
from ropnet_ros.pointcloud2 import cloud_to_structured, to_ros_msg
from ropnet_ros.register_node import RegisterNode, main

TIMEOUT_S = 10.0
STEPS = [
    make_transform((0.5, -0.3, 2.0), (0.15, 0.05, 0.0)),
    make_transform((0.0, 0.4, -1.5), (0.12, -0.04, 0.02)),
    make_transform((0.2, 0.0, 1.0), (0.10, 0.08, -0.01)),
]
_namespaces = itertools.count()


class RecordingBroadcaster:
    """Stands in for tf2_ros.TransformBroadcaster."""

    def __init__(self) -> None:
        self.sent: list[TransformStamped] = []

    def sendTransform(self, transform: TransformStamped) -> None:
        self.sent.append(transform)


class SlowRegistrar(IcpRegistrar):
    """ICP that takes at least ``delay_s`` per registration, to provoke drops."""

    def __init__(self, delay_s: float) -> None:
        super().__init__()
        self.delay_s = delay_s

    def register(self, source: Any, target: Any, initial: Any = None) -> Registration:
        time.sleep(self.delay_s)
        return super().register(source, target, initial)


@pytest.fixture(scope='module')
def context() -> Iterator[Context]:
    ctx = Context()
    # A private domain keeps other processes' /diagnostics out of these tests.
    rclpy.init(context=ctx, domain_id=100 + os.getpid() % 100)
    yield ctx
    rclpy.shutdown(context=ctx)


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


@pytest.fixture
def make_harness(context: Context) -> Iterator[Callable[..., Harness]]:
    harnesses: list[Harness] = []

    def make(
        registrar: Any = None, parameters: dict[str, Any] | None = None, **kwargs: Any
    ) -> Harness:
        overrides = [Parameter(k, value=v) for k, v in (parameters or {}).items()]
        kwargs.setdefault('tf_broadcaster', RecordingBroadcaster())
        node = RegisterNode(
            IcpRegistrar() if registrar is None else registrar,
            context=context,
            namespace=f'/t{next(_namespaces)}',
            parameter_overrides=overrides,
            **kwargs,
        )
        harnesses.append(Harness(context, node))
        return harnesses[-1]

    yield make
    for harness in harnesses:
        harness.close()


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


def test_invalid_parameters_rejected(
    make_harness: Callable[..., Harness], context: Context
) -> None:
    harness = make_harness()
    node = harness.node
    cases = {
        'tracking.max_invalid_in_row': (0, 'out of range'),
        'covariance.position_m2': (-1.0, 'out of range'),
        'base_frame': ('odom', 'base_frame must differ from odom_frame'),
        'registration.voxel_size_m': (0.5, 'read-only'),
        'publish_tf': (3, 'Wrong parameter type'),
    }
    for name, (value, reason) in cases.items():
        (result,) = node.set_parameters([Parameter(name, value=value)])
        assert not result.successful, name
        assert reason in result.reason, (name, result.reason)
    assert node.settings.max_invalid_in_row == 5

    (result,) = node.set_parameters([Parameter('tracking.max_invalid_in_row', value=2)])
    assert result.successful
    assert node.tracker.config.max_invalid_in_row == 2
    node.set_parameters(
        [Parameter('odom_frame', value='map'), Parameter('base_frame', value='base_link')]
    )
    node.process_cloud(cloud_msg(np.random.default_rng(4).normal(size=(30, 3)), 10**9))
    harness.wait_until(lambda: len(harness.odometry) == 1)
    assert harness.odometry[0].header.frame_id == 'map'
    assert harness.odometry[0].child_frame_id == 'base_link'

    with pytest.raises(ParameterError, match=r"qos.reliability must be one of \['best_effort'"):
        RegisterNode(
            IcpRegistrar(),
            context=context,
            namespace='/bad1',
            parameter_overrides=[Parameter('qos.reliability', value='sometimes')],
        )
    with pytest.raises(ParameterError, match='registration.min_fitness'):
        RegisterNode(
            IcpRegistrar(),
            context=context,
            namespace='/bad2',
            parameter_overrides=[Parameter('registration.min_fitness', value=2.0)],
        )
    with pytest.raises(ParameterError, match="device must be 'cpu', 'cuda' or 'cuda:N'"):
        RegisterNode(
            IcpRegistrar(),
            context=context,
            namespace='/bad3',
            parameter_overrides=[Parameter('device', value='tpu')],
        )


def test_parameter_descriptors(make_harness: Callable[..., Harness]) -> None:
    node = make_harness().node
    descriptors = {spec.name: node.describe_parameter(spec.name) for spec in PARAMETERS}
    assert descriptors['checkpoint'].read_only and descriptors['qos.depth'].read_only
    assert not descriptors['odom_frame'].read_only
    assert descriptors['registration.min_fitness'].floating_point_range[0].to_value == 1.0
    assert descriptors['tracking.max_invalid_in_row'].integer_range[0].from_value == 1
    assert all(d.description for d in descriptors.values())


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


def test_help_exits_zero_without_ros(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(['register_node', '--help'])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith('usage: register_node')
    assert 'registration.voxel_size_m' in out and 'tracking.max_invalid_in_row' in out
    assert not rclpy.ok()


def test_main_reports_bad_parameter() -> None:
    code = main(['register_node', '--ros-args', '-p', 'qos.reliability:=sometimes'])
    assert code == 1
    assert not rclpy.ok()


def test_yaml_matches_schema(repo_root: Any) -> None:
    from rclpy.parameter import parameter_dict_from_yaml_file, parameter_value_to_python

    path = repo_root / 'config' / 'register_node.yaml'
    loaded = parameter_dict_from_yaml_file(str(path), target_nodes=['register_node'])
    values = {name: parameter_value_to_python(p.value) for name, p in loaded.items()}
    assert values == {spec.name: spec.default for spec in PARAMETERS}
    assert set(nested_defaults()) == {
        'checkpoint',
        'device',
        'odom_frame',
        'base_frame',
        'publish_tf',
        'publish_overlap_cloud',
        'frames',
        'qos',
        'registration',
        'tracking',
        'local_map',
        'deskew',
        'path',
        'covariance',
        'diagnostics',
    }
    NodeSettings.from_values(values)


def test_registrar_config_mapping() -> None:
    settings = NodeSettings.from_values({'registration.voxel_size_m': 0.25, 'device': 'cuda:1'})
    kwargs = registrar_config_kwargs(
        settings,
        ['preparation.voxel_size_m', 'network.device', 'network.checkpoint', 'other.field'],
    )
    assert kwargs == {
        'preparation.voxel_size_m': 0.25,
        'network.device': 'cuda:1',
        'network.checkpoint': None,
    }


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


def test_parameter_defaults_match_registrar_config() -> None:
    from ropnet_core.registration import RegistrarConfig
    from ropnet_core.registration.config import field_paths

    config = RegistrarConfig()
    kwargs = registrar_config_kwargs(NodeSettings.from_values({}), field_paths())
    assert set(kwargs) == set(REGISTRAR_PARAMETERS.values())
    for name, value in kwargs.items():
        section, leaf = name.split('.')
        expected = getattr(getattr(config, section), leaf)
        # The config's None and the parameter's 0 both mean 'auto'.
        if name == 'preparation.voxel_size_m':
            assert value == 0.0 and expected in (None, 0.0)
        else:
            assert value == expected, name


@pytest.mark.parametrize('compiler', [True, False])
def test_registration_compile_compiles_before_the_first_frame(
    context: Context, tmp_path: Any, monkeypatch: pytest.MonkeyPatch, compiler: bool
) -> None:
    import torch

    from ropnet_core.checkpoint import save_checkpoint
    from ropnet_core.config import ModelConfig
    from ropnet_core.model import ROPNet
    from ropnet_core.registration import Registrar
    from ropnet_core.registration import network as network_module

    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / 'random.pt', ROPNet(ModelConfig()))
    warmed: list[int] = []
    # Compilation itself is tested in test_registrar; here: the node asks for it and warms up.
    monkeypatch.setattr(network_module, 'compile_network', lambda model, device: compiler)
    monkeypatch.setattr(
        Registrar,
        'warm_up',
        lambda self: warmed.append(self.config.preparation.num_points) or 0.0,
    )
    node = RegisterNode(
        context=context,
        namespace=f'/compile{int(compiler)}',
        tf_broadcaster=RecordingBroadcaster(),
        parameter_overrides=[
            Parameter('checkpoint', value=str(checkpoint)),
            Parameter('registration.compile', value=True),
        ],
    )
    try:
        assert node.tracker.registrar.config.network.compile is True
        assert node.tracker.registrar.compiled is compiler
        assert warmed == ([717] if compiler else [])
    finally:
        node.destroy_node()


def test_default_registrar_built_from_parameters(context: Context, tmp_path: Any) -> None:
    import torch

    from ropnet_core.checkpoint import save_checkpoint
    from ropnet_core.config import ModelConfig
    from ropnet_core.model import ROPNet

    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / 'random.pt', ROPNet(ModelConfig()))
    overrides = {
        'checkpoint': str(checkpoint),
        'registration.num_points': 128,
        'registration.max_dense_points': 1500,
        'registration.min_fitness': 0.0,
        'registration.voxel_size_m': 0.2,
    }
    node = RegisterNode(
        context=context,
        namespace='/real',
        tf_broadcaster=RecordingBroadcaster(),
        parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
    )
    harness = Harness(context, node)
    try:
        config = node.tracker.registrar.config
        assert (
            config.network.checkpoint,
            config.preparation.num_points,
            config.preparation.voxel_size_m,
        ) == (str(checkpoint), 128, 0.2)
        frames, _ = scene_frames(2)
        results = [node.process_cloud(cloud_msg(f, (i + 1) * 10**8)) for i, f in enumerate(frames)]
        assert results[0].status is TrackStatus.FIRST
        assert results[1].status is TrackStatus.OK
        harness.wait_until(lambda: len(harness.overlap) == 1)
        cloud = cloud_to_structured(harness.overlap[0])
        assert cloud.shape == (frames[1].shape[0],)
        assert 0.0 <= cloud['overlap'].min() and cloud['overlap'].max() <= 1.0
        assert 0 < int(cloud['representative'].sum()) <= 128
    finally:
        harness.close()


# Frames, path and deskewing --------------------------------------------------------------------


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
