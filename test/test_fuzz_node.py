"""Property-based fuzzing of ``register_node``'s callback, in-process.

The node is built on a private rclpy context with a cheap injected registrar (the ICP double of
``icp_double.py`` behind a ``prepare`` that refuses what ``ropnet_core``'s does) and
``threaded=False``, so :meth:`RegisterNode.process_cloud` runs the whole callback synchronously.
Its publishers are wrapped so that every message it publishes is recorded (and still really
published). Fuzzed messages (those of ``test_fuzz_pointcloud2`` with random headers and stamps,
as duck-typed objects and as rclpy messages) are interleaved with valid frames of a known motion:

* no message makes the callback raise;
* nothing published holds a non-finite number, every rotation is a unit quaternion, every
  overlap score is in [0, 1];
* a message the node refuses leaves the tracker untouched: the next valid frame registers with
  the true motion; a bad frame the tracker took as its reference is left behind within
  ``max_invalid_in_row`` + 1 valid frames.

A second property drives the node with a registrar that misbehaves at random (raises any
exception, returns NaN or non-rigid transforms, NaN fitness, wrong-sized scores): the callback
never raises, never publishes a non-finite number, and, with prediction off, a failed
registration never moves the pose.
"""

from __future__ import annotations

import array
import dataclasses
import itertools
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pytest
import rclpy
from hypothesis import event, given
from hypothesis import strategies as st
from icp_double import (
    IcpRegistrar,
    PreparedCloud,
    Registration,
    make_transform,
    scene_in_sensor,
    synthetic_scene,
)
from pointcloud2_oracle import Cloud, fuzz_settings
from rclpy.context import Context
from rclpy.parameter import Parameter
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from test_fuzz_pointcloud2 import clouds

from ropnet_core.errors import InputError, RegistrationError
from ropnet_ros.odometry import TrackResult, TrackStatus
from ropnet_ros.pointcloud2 import cloud_to_structured, to_ros_msg
from ropnet_ros.register_node import RegisterNode

MAX_INVALID_IN_ROW = 2
STEP = make_transform((0.3, -0.2, 1.5), (0.12, 0.04, 0.0))
"""Valid frames alternate between the identity pose and STEP, so the scene stays in view."""
FRAME_PERIOD_NS = 100_000_000
START_NS = 1_000 * 10**9
_namespaces = itertools.count()


class GuardedIcpRegistrar(IcpRegistrar):
    """The ICP double whose ``prepare`` refuses what ``ropnet_core.registrar.Registrar`` refuses.

    ``prepare`` raises InputError for fewer than ``min_points`` distinct finite points and for
    coincident or collinear points (or a covariance that overflows), as the real one documents.
    """

    def __init__(self, min_points: int = 32) -> None:
        super().__init__()
        self.min_points = min_points

    def prepare(self, cloud: np.ndarray) -> PreparedCloud:
        points = np.asarray(cloud, dtype=np.float64)[:, :3]
        points = points[np.isfinite(points).all(axis=1)]
        distinct = np.unique(points, axis=0)
        if distinct.shape[0] < self.min_points:
            raise InputError(f'too few usable points: {distinct.shape[0]} distinct')
        with np.errstate(all='ignore'):
            covariance = np.cov(distinct.T)
        if not np.isfinite(covariance).all():
            raise InputError('the points overflow float64 arithmetic')
        eigenvalues = np.linalg.eigvalsh(covariance)
        if eigenvalues[1] <= 1e-9 * eigenvalues[2]:
            raise InputError('the points are collinear or coincident')
        return super().prepare(points)


class RecordingPublisher:
    """Wraps a publisher: records every message, then really publishes it (serialises it)."""

    def __init__(self, publisher: Any, sink: list[Any]) -> None:
        self.publisher = publisher
        self.sink = sink

    def publish(self, msg: Any) -> None:
        self.sink.append(msg)
        self.publisher.publish(msg)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.publisher, name)


class RecordingBroadcaster:
    """Stands in for tf2_ros.TransformBroadcaster."""

    def __init__(self, sink: list[Any]) -> None:
        self.sink = sink

    def sendTransform(self, transform: Any) -> None:
        self.sink.append(transform)


@pytest.fixture(scope='module')
def context() -> Iterator[Context]:
    ctx = Context()
    rclpy.init(context=ctx, domain_id=100 + (os.getpid() + 37) % 100)
    yield ctx
    rclpy.shutdown(context=ctx)


@dataclass
class NodeUnderTest:
    """The node, everything it published, and the valid frame sequence."""

    node: RegisterNode
    published: list[Any]
    frames: tuple[PointCloud2, PointCloud2]
    """Valid clouds seen from the identity pose and from STEP."""
    next_index: int = 0
    """Index of the next valid frame (pose: identity for even, STEP for odd)."""
    reference_pose: np.ndarray | None = None
    """Pose of the frame the tracker holds as its reference; None when it is a bad frame."""

    def __repr__(self) -> str:
        return f'NodeUnderTest(next_index={self.next_index})'

    def _repr_pretty_(self, printer: Any, cycle: bool) -> None:
        printer.text(repr(self))  # hypothesis prints fixtures with this

    def pose(self, index: int) -> np.ndarray:
        return STEP if index % 2 else np.eye(4)

    def stamp_ns(self, index: int) -> int:
        return START_NS + index * FRAME_PERIOD_NS

    def feed_valid(self) -> TrackResult:
        """Process the next valid frame; check a registered one against the true motion."""
        index = self.next_index
        self.next_index += 1
        msg = self.frames[index % 2]
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(self.stamp_ns(index), 10**9)
        result = self.node.process_cloud(msg)
        assert result is not None, 'a valid frame was refused'
        if result.status is TrackStatus.OK and self.reference_pose is not None:
            expected = np.linalg.inv(self.reference_pose) @ self.pose(index)
            np.testing.assert_allclose(result.T_prev_current, expected, atol=1e-6)
        if not keeps_reference(result):
            self.reference_pose = self.pose(index)
        return result

    def feed_bad(self, msg: Any) -> TrackResult | None:
        """Process a fuzzed message; it must not raise."""
        result = self.node.process_cloud(msg)
        event(
            'bad: refused'
            if result is None
            else f'bad: {result.status.value}'
            + (' (reinitialised)' if result.reinitialised else '')
        )
        if result is not None and not keeps_reference(result):
            self.reference_pose = None
        return result

    def check_published(self) -> None:
        for msg in self.published:
            assert_finite_message(msg)
        self.published.clear()


def keeps_reference(result: TrackResult) -> bool:
    """The frame did not become the reference (an invalid registration, no re-initialisation)."""
    invalid = result.status in (TrackStatus.INVALID, TrackStatus.PREDICTED)
    return invalid and not result.reinitialised


def make_node(context: Context, registrar: Any) -> NodeUnderTest:
    published: list[Any] = []
    overrides = [Parameter('tracking.max_invalid_in_row', value=MAX_INVALID_IN_ROW)]
    node = RegisterNode(
        registrar,
        tf_broadcaster=RecordingBroadcaster(published),
        threaded=False,
        context=context,
        namespace=f'/fuzz{next(_namespaces)}',
        parameter_overrides=overrides,
    )
    for name in ('relative_pub', 'odometry_pub', 'overlap_pub'):
        setattr(node, name, RecordingPublisher(getattr(node, name), published))
    scene = synthetic_scene(600)
    frames = tuple(cloud_msg(scene_in_sensor(scene, pose), 0) for pose in (np.eye(4), STEP))
    return NodeUnderTest(node=node, published=published, frames=frames)


@pytest.fixture(scope='module')
def tracked(context: Context) -> Iterator[NodeUnderTest]:
    under_test = make_node(context, GuardedIcpRegistrar())
    yield under_test
    under_test.node.destroy_node()


def cloud_msg(points: np.ndarray, stamp_ns: int, frame_id: str = 'lidar') -> PointCloud2:
    arr = np.zeros(points.shape[0], dtype=[('x', 'f4'), ('y', 'f4'), ('z', 'f4')])
    arr['x'], arr['y'], arr['z'] = points.T
    header = Header(frame_id=frame_id)
    header.stamp.sec, header.stamp.nanosec = divmod(stamp_ns, 10**9)
    return to_ros_msg(arr, header, PointCloud2, PointField)


def assert_finite_message(msg: Any, where: str = '') -> None:
    """Every float in an rclpy message is finite; quaternions are unit; overlap in [0, 1]."""
    where = where or type(msg).__name__
    if isinstance(msg, PointCloud2):
        cloud = cloud_to_structured(msg)
        for name in ('x', 'y', 'z', 'overlap'):
            assert np.isfinite(cloud[name]).all(), f'{where}.{name} is not finite'
        assert ((cloud['overlap'] >= 0) & (cloud['overlap'] <= 1)).all()
        return
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        path = f'{where}.{name}'
        if hasattr(value, 'get_fields_and_field_types'):
            assert_finite_message(value, path)
            if {'x', 'y', 'z', 'w'} == set(value.get_fields_and_field_types()):
                norm = math.sqrt(value.x**2 + value.y**2 + value.z**2 + value.w**2)
                assert abs(norm - 1.0) < 1e-6, f'{path} is not a unit quaternion'
        elif isinstance(value, float):
            assert math.isfinite(value), f'{path} = {value}'
        elif isinstance(value, (np.ndarray, array.array)) and np.asarray(value).dtype.kind == 'f':
            assert np.isfinite(np.asarray(value)).all(), f'{path} is not finite'


# Strategies ------------------------------------------------------------------------------------


@dataclass
class Stamp:
    """A duck-typed builtin_interfaces/Time (any value)."""

    sec: Any
    nanosec: Any


@dataclass
class DuckHeader:
    """A duck-typed std_msgs/Header."""

    stamp: Any
    frame_id: Any


@st.composite
def stamps(draw: st.DrawFn, last_ns: int) -> tuple[int, int]:
    """(sec, nanosec) around the last valid stamp: same, slightly later, backwards, far."""
    choice = draw(st.sampled_from(['next', 'same', 'backwards', 'future', 'zero', 'int32_max']))
    stamp_ns = {
        'next': last_ns + draw(st.integers(1, FRAME_PERIOD_NS - 1)),
        'same': last_ns,
        'backwards': last_ns - draw(st.integers(1, 10**12)),
        'future': last_ns + draw(st.integers(10**9, 10**15)),
        'zero': 0,
        'int32_max': (2**31 - 1) * 10**9,
    }[choice]
    return divmod(max(stamp_ns, 0), 10**9)


FRAME_IDS = st.one_of(
    st.sampled_from(['lidar', '', 'a' * 300, '/odom', 'odom', 'x y']), st.text(max_size=8)
)


@st.composite
def rclpy_messages(draw: st.DrawFn, cloud: Cloud, last_ns: int) -> PointCloud2 | None:
    """``cloud`` as an rclpy message a subscription could deliver (None when it cannot)."""
    sec, nanosec = draw(stamps(last_ns))
    try:
        fields = [
            PointField(
                name=f.name, offset=f.offset, datatype=f.datatype, count=f.count, check_fields=True
            )
            for f in cloud.fields
        ]
        header = Header(frame_id=draw(FRAME_IDS), check_fields=True)
        header.stamp.sec, header.stamp.nanosec = sec, nanosec
        return PointCloud2(
            header=header,
            height=cloud.height,
            width=cloud.width,
            fields=fields,
            is_bigendian=cloud.is_bigendian,
            point_step=cloud.point_step,
            row_step=cloud.row_step,
            data=array.array('B', cloud.data),
            is_dense=cloud.is_dense,
            check_fields=True,
        )
    except (AssertionError, AttributeError, TypeError, ValueError, OverflowError):
        return None


@st.composite
def duck_messages(draw: st.DrawFn, cloud: Cloud, last_ns: int) -> Any:
    """``cloud`` with a duck-typed header whose stamp or frame may be of any type."""
    sec, nanosec = draw(stamps(last_ns))
    stamp = draw(
        st.sampled_from(
            [
                Stamp(sec, nanosec),
                Stamp(sec, nanosec),
                Stamp(float(sec), 0.5),
                Stamp(math.nan, 0),
                Stamp(math.inf, 0),
                Stamp(-5, 2 * 10**9),
                Stamp('1', '2'),
                Stamp(None, 0),
                Stamp(2**70, 0),
                None,
            ]
        )
    )
    header = draw(
        st.sampled_from(
            [DuckHeader(stamp, draw(FRAME_IDS)), DuckHeader(stamp, draw(FRAME_IDS)), None]
        )
    )
    msg = replace(cloud)
    if header is not None:
        msg.header = header  # type: ignore[attr-defined]
    return msg


@st.composite
def corrupted_frames(draw: st.DrawFn, under_test: NodeUnderTest) -> PointCloud2:
    """The last valid frame's cloud with NaN/Inf, huge outliers or duplicated points mixed in.

    Seen from the reference's pose, so that taking it as the reference keeps the truth known.
    """
    index = max(under_test.next_index - 1, 0)
    source = cloud_to_structured(under_test.frames[index % 2])
    points = np.stack([source[n] for n in 'xyz'], axis=1).astype(np.float64)
    kind = draw(st.sampled_from(['nan', 'inf', 'outliers', 'duplicates', 'subset']))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    fraction = draw(st.sampled_from([0.01, 0.2, 0.6, 0.99]))
    chosen = rng.random(points.shape[0]) < fraction
    if kind in ('nan', 'inf'):
        points[chosen, rng.integers(0, 3)] = np.nan if kind == 'nan' else -np.inf
    elif kind == 'outliers':
        points[chosen] = rng.choice([1e30, -3e38, 1e6], size=(int(chosen.sum()), 3))
    elif kind == 'duplicates':
        points[chosen] = points[0]
    else:
        points = points[~chosen]
    msg = cloud_msg(points, 0)
    last_ns = under_test.stamp_ns(index)
    msg.header.stamp.sec, msg.header.stamp.nanosec = draw(stamps(last_ns))
    return msg


@st.composite
def bad_messages(draw: st.DrawFn, under_test: NodeUnderTest) -> Any:
    last_ns = under_test.stamp_ns(max(under_test.next_index - 1, 0))
    kind = draw(st.sampled_from(['duck', 'rclpy', 'rclpy', 'corrupted']))
    if kind == 'corrupted':
        return draw(corrupted_frames(under_test))
    cloud = draw(clouds())
    if kind == 'rclpy':
        msg = draw(rclpy_messages(cloud, last_ns))
        if msg is not None:
            return msg
    return draw(duck_messages(cloud, last_ns))


# Properties ------------------------------------------------------------------------------------


@pytest.mark.slow  # about 17 s on two busy cores: 450 examples of 1-4 fuzzed messages
@fuzz_settings(450)
@given(data=st.data())
def test_bad_messages_never_crash_and_valid_frames_still_register(
    tracked: NodeUnderTest, data: st.DataObject
) -> None:
    under_test = tracked
    under_test.published.clear()  # what a failed (shrunk) example left behind
    under_test.feed_valid()
    for _ in range(data.draw(st.integers(1, 4), label='burst')):
        under_test.feed_bad(data.draw(bad_messages(under_test), label='bad'))
        under_test.node.publish_diagnostics()
    # The node recovers: within max_invalid_in_row + 1 valid frames one registers with the
    # true motion (feed_valid checks it) from a valid reference.
    for _ in range(MAX_INVALID_IN_ROW + 2):
        known_reference = under_test.reference_pose is not None
        result = under_test.feed_valid()
        if result.status is TrackStatus.OK and known_reference:
            break
    else:
        pytest.fail('valid frames no longer register after bad messages')
    under_test.check_published()


def test_a_refused_message_leaves_the_tracker_untouched(context: Context) -> None:
    under_test = make_node(context, GuardedIcpRegistrar())
    try:
        under_test.feed_valid()
        pose = under_test.node.tracker.T_odom_current
        duck = Cloud(
            height=1,
            width=2,
            fields=[],
            is_bigendian=False,
            point_step=4,
            row_step=8,
            data=bytes(8),
        )
        duck.header = DuckHeader(Stamp(math.nan, 0), 'lidar')  # type: ignore[attr-defined]
        empty = cloud_msg(np.zeros((0, 3)), START_NS + 5)
        nan = cloud_msg(np.full((50, 3), np.nan), START_NS + 6)
        for msg in (duck, empty, nan):
            assert under_test.node.process_cloud(msg) is None
        np.testing.assert_array_equal(under_test.node.tracker.T_odom_current, pose)
        assert under_test.node.stats.malformed == 1 and under_test.node.stats.rejected == 2
        assert under_test.feed_valid().status is TrackStatus.OK
        under_test.check_published()
    finally:
        under_test.node.destroy_node()


# A registrar that misbehaves -------------------------------------------------------------------


class ChaosRegistrar(GuardedIcpRegistrar):
    """The guarded ICP double whose next ``register`` does what ``plan`` says."""

    def __init__(self) -> None:
        super().__init__()
        self.plan: tuple[str, Any] = ('honest', None)

    def register(
        self, source: PreparedCloud, target: PreparedCloud, initial: np.ndarray | None = None
    ) -> Registration:
        kind, value = self.plan
        if kind == 'raise':
            raise value
        honest = super().register(source, target, initial)
        if kind == 'honest':
            return honest
        return replace(honest, **value)


def _matrix(kind: str) -> np.ndarray:
    T = STEP.copy()
    if kind == 'nan':
        T[0, 3] = np.nan
    elif kind == 'inf':
        T[1, 1] = np.inf
    elif kind == 'scaled':
        T[:3, :3] *= 2.0
    elif kind == 'shear':
        T[0, 1] += 0.3
    elif kind == 'last_row':
        T[3] = [0.1, 0.0, 0.0, 1.0]
    elif kind == 'shape':
        return T[:3]
    elif kind == 'huge':
        T[:3, 3] = 1e300
    return T


CHAOS = st.one_of(
    st.tuples(
        st.just('raise'),
        st.sampled_from(
            [
                InputError('too few points'),
                RegistrationError('no estimate'),
                RuntimeError('CUDA error: device-side assert'),
                np.linalg.LinAlgError('SVD failed'),
                FloatingPointError('overflow'),
                ValueError('bad value'),
                IndexError('index 9'),
                KeyError('missing'),
                ZeroDivisionError('division by zero'),
            ]
        ),
    ),
    st.tuples(
        st.just('lie'),
        st.fixed_dictionaries(
            {},
            optional={
                'T_target_source': st.sampled_from(
                    ['nan', 'inf', 'scaled', 'shear', 'last_row', 'shape', 'huge']
                ).map(_matrix),
                'valid': st.booleans(),
                'fitness': st.sampled_from(
                    [math.nan, math.inf, -math.inf, -1.0, 0.0, 2.0, 1e-300]
                ),
                'inlier_rmse': st.sampled_from([math.nan, math.inf, -1.0]),
                'overlap_score': st.sampled_from(
                    [
                        np.full(3, 0.5, np.float32),
                        np.full(600, np.nan, np.float32),
                        np.full(600, np.inf, np.float32),
                        np.full(600, -7.0),
                        np.zeros(0),
                    ]
                ),
                'representative_idx': st.sampled_from(
                    [np.array([-1]), np.array([10**9]), np.array([np.nan]), np.zeros(0, np.int64)]
                ),
            },
        ),
    ),
    st.just(('honest', None)),
)


@pytest.fixture(scope='module')
def chaotic(context: Context) -> Iterator[NodeUnderTest]:
    under_test = make_node(context, ChaosRegistrar())
    # Prediction off: a failed registration must then leave the pose exactly where it was (with
    # prediction on it moves by the motion prior, which an accepted lie may have fed).
    tracker = under_test.node.tracker
    tracker.config = dataclasses.replace(tracker.config, predict_on_invalid=False)
    yield under_test
    under_test.node.destroy_node()


@pytest.mark.slow
@fuzz_settings(300)
@given(plans=st.lists(CHAOS, min_size=1, max_size=4))
def test_a_misbehaving_registrar_never_crashes_the_node_or_moves_the_pose(
    chaotic: NodeUnderTest, plans: list[tuple[str, Any]]
) -> None:
    under_test = chaotic
    registrar: ChaosRegistrar = under_test.node._registrar  # type: ignore[assignment]
    registrar.plan = ('honest', None)
    under_test.published.clear()
    under_test.reference_pose = None  # a lie may have been taken as the reference
    under_test.feed_valid()
    for plan in plans:
        registrar.plan = plan
        pose = under_test.node.tracker.T_odom_current
        index = under_test.next_index
        under_test.next_index += 1
        msg = under_test.frames[index % 2]
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(under_test.stamp_ns(index), 10**9)
        result = under_test.node.process_cloud(msg)
        moved = not np.array_equal(under_test.node.tracker.T_odom_current, pose)
        event(f'{plan[0]}: ' + ('refused' if result is None else result.status.value))
        if result is None or result.status is not TrackStatus.OK:
            assert not moved, f'the pose moved on a failed registration ({plan})'
        else:
            T = under_test.node.tracker.T_odom_current
            assert np.isfinite(T).all()
            rotation = Rotation.from_matrix(T[:3, :3]).as_matrix()
            np.testing.assert_allclose(T[:3, :3], rotation, atol=1e-6)
        if result is not None and not keeps_reference(result):
            under_test.reference_pose = under_test.pose(index) if plan[0] == 'honest' else None
        under_test.node.publish_diagnostics()
    under_test.check_published()
