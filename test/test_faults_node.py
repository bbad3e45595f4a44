"""Faults of the input stream through ``RegisterNode.process_cloud``: each one is logged, shows in
``/diagnostics``, and the next good clouds register again without a restart.

The registrar is the ICP double of ``icp_double.py`` (the checkpoint fault uses a small random
ROPNet); every assertion on outputs is on messages a probe node received.
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import TransformStamped
from icp_double import IcpRegistrar, make_transform, scene_in_sensor, synthetic_scene
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from ropnet_core.errors import CheckpointError
from ropnet_ros.odometry import TrackStatus
from ropnet_ros.pointcloud2 import to_ros_msg
from ropnet_ros.register_node import RegisterNode

TIMEOUT_S = 10.0
STEP = make_transform((0.0, 0.0, 2.0), (0.1, 0.03, 0.0))
_namespaces = itertools.count()
ICP = object()
"""``make_probe``'s default registrar: the ICP double (None builds the node's own)."""


@pytest.fixture(scope='module')
def context() -> Iterator[Context]:
    ctx = Context()
    rclpy.init(context=ctx, domain_id=120 + os.getpid() % 80)
    yield ctx
    rclpy.shutdown(context=ctx)


class RecordingLogger:
    """Stands in for the node's logger: keeps ``(level, message)``."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []
        self.throttled: list[str] = []

    def __getattr__(self, level: str) -> Callable[..., None]:
        def log(message: str, **kwargs: Any) -> None:
            self.lines.append((level, message))
            if 'throttle_duration_sec' in kwargs:
                self.throttled.append(message)

        return log


class Probe:
    """The node under test, what it published and what it logged."""

    def __init__(self, context: Context, node: RegisterNode) -> None:
        self.node = node
        self.logger = RecordingLogger()
        node.get_logger = lambda: self.logger
        self.probe = Node('probe', context=context, namespace=node.get_namespace())
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(node)
        self.executor.add_node(self.probe)
        self.relative: list[TransformStamped] = []
        self.odometry: list[Odometry] = []
        self.diagnostics: list[DiagnosticArray] = []
        for topic, kind, into in (
            (node.relative_pub.topic_name, TransformStamped, self.relative),
            (node.odometry_pub.topic_name, Odometry, self.odometry),
            ('/diagnostics', DiagnosticArray, self.diagnostics),
        ):
            self.probe.create_subscription(kind, topic, into.append, 10)
        self.wait_until(
            lambda: (
                node.relative_pub.get_subscription_count() > 0
                and node.odometry_pub.get_subscription_count() > 0
                and node.diagnostics_pub.get_subscription_count() > 0
            )
        )

    def wait_until(self, predicate: Callable[[], bool]) -> None:
        deadline = time.monotonic() + TIMEOUT_S
        while not predicate():
            assert time.monotonic() < deadline, 'timed out waiting'
            self.executor.spin_once(timeout_sec=0.02)

    def status(self) -> DiagnosticStatus:
        """The status of a ``/diagnostics`` message published now and received."""
        count = len(self.diagnostics)
        self.node.publish_diagnostics()
        self.wait_until(lambda: len(self.diagnostics) > count)
        return self.diagnostics[-1].status[0]

    def warnings(self) -> list[str]:
        return [m for level, m in self.logger.lines if level in ('warning', 'warn', 'error')]

    def close(self) -> None:
        self.executor.shutdown()
        self.probe.destroy_node()
        self.node.destroy_node()


@pytest.fixture
def make_probe(context: Context) -> Iterator[Callable[..., Probe]]:
    probes: list[Probe] = []

    def make(registrar: Any = ICP, parameters: dict[str, Any] | None = None, **kwargs: Any):
        node = RegisterNode(
            IcpRegistrar() if registrar is ICP else registrar,
            context=context,
            namespace=f'/f{next(_namespaces)}',
            parameter_overrides=[Parameter(k, value=v) for k, v in (parameters or {}).items()],
            **kwargs,
        )
        probes.append(Probe(context, node))
        return probes[-1]

    yield make
    for probe in probes:
        probe.close()


def values_of(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def frame_points(index: int) -> np.ndarray:
    """The synthetic room seen from pose ``STEP ** index`` (m)."""
    pose = np.linalg.matrix_power(STEP, index)
    return scene_in_sensor(synthetic_scene(1500, seed=3), pose)


def cloud(
    points: np.ndarray, stamp_ns: int, frame_id: str = 'lidar', layout: str = 'xyzi'
) -> PointCloud2:
    """A PointCloud2 of ``points``: ``xyzi`` (float32 x, y, z, intensity) or ``xyz64`` (float64
    x, y, z with a uint16 ring before them)."""
    if layout == 'xyzi':
        dtype = [('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('intensity', 'f4')]
    else:
        dtype = [('ring', 'u2'), ('x', 'f8'), ('y', 'f8'), ('z', 'f8')]
    arr = np.zeros(points.shape[0], dtype=dtype)
    arr['x'], arr['y'], arr['z'] = points.T
    header = Header(frame_id=frame_id)
    header.stamp.sec, header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return to_ros_msg(arr, header, PointCloud2, PointField)


def start(probe: Probe, frames: int = 2) -> None:
    """Good frames 0..frames-1 at 10 Hz from t = 1 s; all registered."""
    for i in range(frames):
        result = probe.node.process_cloud(cloud(frame_points(i), 10**9 + i * 10**8))
        assert result.status in (TrackStatus.FIRST, TrackStatus.OK)
    probe.wait_until(lambda: len(probe.odometry) == frames)


def assert_registers_again(probe: Probe, first_index: int, stamp_ns: int) -> None:
    """The next good frame registers (status ok, a relative transform published) and the
    diagnostics are OK again."""
    relative = len(probe.relative)
    result = probe.node.process_cloud(cloud(frame_points(first_index), stamp_ns))
    assert result is not None and result.status is TrackStatus.OK
    probe.wait_until(lambda: len(probe.relative) > relative)
    status = probe.status()
    assert status.level == DiagnosticStatus.OK and status.message == 'tracking'


@pytest.mark.parametrize(
    ('name', 'corrupt', 'log'),
    [
        ('all NaN', lambda p: np.full_like(p, np.nan), 'none of its 1500 points is usable'),
        ('all inf', lambda p: np.full_like(p, np.inf), 'none of its 1500 points is usable'),
        ('no return', np.zeros_like, 'at the origin: a beam without a return'),
        ('empty', lambda p: p[:0], 'empty cloud refused (0 points)'),
    ],
)
def test_a_cloud_without_usable_points_is_refused_and_reported(
    make_probe: Callable[..., Probe], name: str, corrupt: Callable, log: str
) -> None:
    probe = make_probe()
    start(probe)
    odometry = len(probe.odometry)
    assert probe.node.process_cloud(cloud(corrupt(frame_points(2)), 12 * 10**8)) is None, name
    assert any(log in line for line in probe.warnings())
    status = probe.status()
    values = values_of(status)
    assert status.level == DiagnosticStatus.WARN and log in status.message
    assert log in values['last fault'] and values['refused clouds'] == '1'
    assert values['input faults in a row'] == '1'
    assert len(probe.odometry) == odometry  # nothing published for the refused cloud
    assert probe.node.stats.last_status == 'ok'
    assert_registers_again(probe, 2, 13 * 10**8)


def test_a_fault_of_another_kind_is_always_logged_repeats_are_throttled(
    make_probe: Callable[..., Probe],
) -> None:
    probe = make_probe()
    start(probe)
    empty = cloud(frame_points(2)[:0], 12 * 10**8)
    no_return = cloud(np.zeros((1500, 3)), 13 * 10**8)
    for msg in (empty, no_return, empty, empty):
        assert probe.node.process_cloud(msg) is None
    assert probe.warnings() == [
        'empty cloud refused (0 points)',
        (
            'cloud refused: none of its 1500 points is usable (non-finite, or at the origin: a '
            'beam without a return)'
        ),
        'empty cloud refused (0 points)',
        'empty cloud refused (0 points)',
    ]
    assert probe.logger.throttled == ['empty cloud refused (0 points)']
    assert values_of(probe.status())['input faults in a row'] == '4'
    assert_registers_again(probe, 2, 14 * 10**8)


def test_nan_and_inf_points_are_dropped_and_the_rest_registers(
    make_probe: Callable[..., Probe],
) -> None:
    probe = make_probe()
    start(probe)
    points = frame_points(2)
    points[::7] = np.nan
    points[3::11, 1] = np.inf
    points[5::13, 2] = -np.inf
    relative = len(probe.relative)
    result = probe.node.process_cloud(cloud(points, 12 * 10**8))
    assert result.status is TrackStatus.OK
    probe.wait_until(lambda: len(probe.relative) > relative)
    message = probe.relative[-1].transform
    assert np.isfinite([message.translation.x, message.translation.y, message.rotation.w]).all()
    values = values_of(probe.status())
    kept = int(np.isfinite(points).all(axis=1).sum())
    assert values['points in'] == '1500' and values['points used'] == str(kept)


def test_a_stamp_going_backwards_resets_warns_and_tracking_continues(
    make_probe: Callable[..., Probe],
) -> None:
    probe = make_probe()
    start(probe, frames=3)
    # A bag looping: back to the first stamp and the first view.
    result = probe.node.process_cloud(cloud(frame_points(0), 10**9))
    assert result.status is TrackStatus.RESET
    assert any('stamp went backwards by 0.200 s' in line for line in probe.warnings())
    status = probe.status()
    assert status.level == DiagnosticStatus.WARN and 'stamp went backwards' in status.message
    assert values_of(status)['resets'] == '1'
    assert_registers_again(probe, 1, 11 * 10**8)


def test_a_frame_id_change_is_logged_and_registration_goes_on(
    make_probe: Callable[..., Probe],
) -> None:
    probe = make_probe()
    start(probe)
    odometry = len(probe.odometry)
    result = probe.node.process_cloud(cloud(frame_points(2), 12 * 10**8, frame_id='lidar_front'))
    assert result.status is TrackStatus.OK
    probe.wait_until(lambda: len(probe.odometry) > odometry)
    assert probe.odometry[-1].child_frame_id == 'lidar_front'
    assert probe.relative[-1].header.frame_id == 'lidar'
    assert probe.relative[-1].child_frame_id == 'lidar_front'
    assert any("from 'lidar' to 'lidar_front'" in line for line in probe.warnings())
    values = values_of(probe.status())
    assert "to 'lidar_front'" in values['last fault'] and values['cloud frame'] == 'lidar_front'
    assert_registers_again(probe, 3, 13 * 10**8)


def test_a_field_layout_change_mid_stream_is_decoded_and_logged(
    make_probe: Callable[..., Probe],
) -> None:
    probe = make_probe()
    start(probe)
    result = probe.node.process_cloud(cloud(frame_points(2), 12 * 10**8, layout='xyz64'))
    assert result.status is TrackStatus.OK
    np.testing.assert_allclose(result.T_prev_current, STEP, atol=0.02)
    changes = [line for line in probe.warnings() if 'field layout changed' in line]
    assert len(changes) == 1
    assert 'x:0:f4' in changes[0] and 'ring:0:u2 x:2:f8' in changes[0]
    values = values_of(probe.status())
    assert values['field layout'].startswith('ring:0:u2 x:2:f8 y:10:f8 z:18:f8 / 26 B')
    # Back to the first layout: decoded too, logged again.
    assert_registers_again(probe, 3, 13 * 10**8)
    assert len([line for line in probe.warnings() if 'field layout changed' in line]) == 2


def test_a_checkpoint_that_fails_to_load_keeps_the_node_up_until_it_loads(
    make_probe: Callable[..., Probe], tmp_path: Path
) -> None:
    import torch
    from synthetic_scenes import SMALL_MODEL

    from ropnet_core.checkpoint import save_checkpoint
    from ropnet_core.model import ROPNet

    path = tmp_path / 'model.pt'
    path.write_bytes(b'not a checkpoint')
    parameters = {
        'checkpoint': str(path),
        'registration.num_points': 128,
        'registration.max_dense_points': 1500,
        'registration.min_fitness': 0.0,
        'registration.voxel_size_m': 0.2,
    }
    with pytest.raises(CheckpointError, match='model.pt cannot be read'):
        make_probe(parameters={**parameters, 'checkpoint_retry_s': 0.0}, registrar=None)
    by_default = make_probe(parameters=parameters, registrar=None)
    assert by_default.status().level == DiagnosticStatus.ERROR
    assert by_default.node.process_cloud(cloud(frame_points(0), 10**9)) is None
    probe = make_probe(parameters=parameters, registrar=None, registrar_retry_s=3600.0)
    errors = [m for level, m in probe.logger.lines if level == 'error']
    status = probe.status()
    assert status.level == DiagnosticStatus.ERROR and 'model.pt cannot be read' in status.message
    assert values_of(status)['registrar'].endswith('not a torch file')
    assert probe.node.process_cloud(cloud(frame_points(0), 10**9)) is None
    assert any('no registrar' in line for line in probe.warnings())
    assert probe.node.stats.rejected == 1 and not probe.odometry
    assert not errors  # the start was logged before the probe's logger was attached
    assert not probe.node.retry_registrar()  # still the damaged file
    assert any('still unavailable' in m for level, m in probe.logger.lines if level == 'error')

    torch.manual_seed(0)
    save_checkpoint(path, ROPNet(SMALL_MODEL))
    assert probe.node.retry_registrar()
    assert probe.status().level != DiagnosticStatus.ERROR
    results = [
        probe.node.process_cloud(cloud(frame_points(i), (11 + i) * 10**8)) for i in range(2)
    ]
    assert [r.status for r in results] == [TrackStatus.FIRST, TrackStatus.OK]
    probe.wait_until(lambda: len(probe.relative) == 1)
    assert values_of(probe.status())['registrar'] == 'ready'
