"""Tests of ropnet_ros.messages with rclpy and rosbags message classes."""

from __future__ import annotations

import numpy as np
import pytest
from icp_double import make_transform
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from ropnet_ros.errors import RopnetRosError
from ropnet_ros.messages import (
    MessageTypes,
    covariance_matrix,
    make_header,
    make_odometry,
    make_overlap_cloud,
    make_transform_stamped,
    ns_to_stamp_parts,
    rclpy_message_types,
    rosbags_message_types,
    se3_log,
    stamp_to_ns,
    twist_from_relative,
)
from ropnet_ros.pointcloud2 import cloud_to_structured, overlap_colormap, unpack_rgb


@pytest.fixture(scope='module')
def typestore() -> object:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture(params=['rclpy', 'rosbags'])
def types(request: pytest.FixtureRequest, typestore: object) -> MessageTypes:
    return rclpy_message_types() if request.param == 'rclpy' else rosbags_message_types(typestore)


def roundtrip(msg: object, types: MessageTypes, typestore: object) -> object:
    """Serialise and deserialise as a subscriber or a bag reader would."""
    if hasattr(msg, '__msgtype__'):
        return typestore.deserialize_cdr(
            typestore.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__
        )
    from rclpy.serialization import deserialize_message, serialize_message

    return deserialize_message(serialize_message(msg), type(msg))


def header(types: MessageTypes, frame_id: str = 'lidar') -> object:
    return types.Header(stamp=types.Time(sec=3, nanosec=250), frame_id=frame_id)


def hat(twist: np.ndarray) -> np.ndarray:
    v, w = twist[:3], twist[3:]
    X = np.zeros((4, 4))
    X[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    X[:3, 3] = v
    return X


def test_stamp_conversions() -> None:
    assert ns_to_stamp_parts(3_000_000_250) == (3, 250)
    assert stamp_to_ns(type('T', (), {'sec': 3, 'nanosec': 250})) == 3_000_000_250


def test_transform_stamped(types: MessageTypes, typestore: object) -> None:
    T = make_transform((10, -20, 30), (1.0, -2.0, 0.5))
    msg = roundtrip(
        make_transform_stamped(T, header(types, 'prev'), 'cur', types), types, typestore
    )
    assert msg.header.frame_id == 'prev' and msg.child_frame_id == 'cur'
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (3, 250)
    tr, q = msg.transform.translation, msg.transform.rotation
    np.testing.assert_allclose([tr.x, tr.y, tr.z], T[:3, 3])
    R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)
    assert q.w >= 0


def test_make_header_copies_stamp(types: MessageTypes) -> None:
    source = header(types)
    made = make_header(types, source.stamp, 'odom')
    assert made.frame_id == 'odom' and made.stamp is not source.stamp
    assert made.stamp.nanosec == 250


def test_odometry(types: MessageTypes, typestore: object) -> None:
    T = make_transform((0, 0, 45), (3.0, 4.0, 0.0))
    twist = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.2])
    pose_cov = covariance_matrix(np.full(6, 1e-4))
    msg = roundtrip(
        make_odometry(
            T,
            header(types, 'odom'),
            'base',
            types,
            twist=twist,
            pose_covariance=pose_cov,
            twist_covariance=covariance_matrix(np.full(6, 1e-2), 0.5),
        ),
        types,
        typestore,
    )
    assert msg.header.frame_id == 'odom' and msg.child_frame_id == 'base'
    p = msg.pose.pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], [3, 4, 0])
    assert msg.pose.pose.orientation.z == pytest.approx(np.sin(np.pi / 8))
    assert msg.twist.twist.linear.x == 1.0 and msg.twist.twist.angular.z == 0.2
    cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(cov, pose_cov)
    np.testing.assert_allclose(np.diag(np.asarray(msg.twist.covariance).reshape(6, 6)), 2e-2)
    with pytest.raises(RopnetRosError, match=r'twist must be \(6,\)'):
        make_odometry(T, header(types), 'base', types, twist=np.zeros(3))
    with pytest.raises(RopnetRosError, match=r'finite \(4, 4\) transform'):
        make_odometry(np.full((4, 4), np.nan), header(types), 'base', types)


def test_se3_log_inverts_exp() -> None:
    for twist in (
        np.array([0.3, -0.1, 0.05, 0.1, -0.2, 0.4]),
        np.array([1.0, 2.0, 3.0, 0.0, 0.0, 0.0]),
        np.array([0.0, 0.5, 0.0, 0.0, 0.0, 2.5]),
    ):
        np.testing.assert_allclose(se3_log(expm(hat(twist))), twist, atol=1e-9)


def test_twist_from_relative() -> None:
    twist = np.array([2.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    T = expm(hat(twist * 0.1))
    np.testing.assert_allclose(twist_from_relative(T, 0.1), twist, atol=1e-9)
    np.testing.assert_array_equal(twist_from_relative(T, 0.0), np.zeros(6))
    np.testing.assert_array_equal(twist_from_relative(T, None), np.zeros(6))


def test_covariance_matrix() -> None:
    base = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
    np.testing.assert_allclose(np.diag(covariance_matrix(base)), base)
    np.testing.assert_allclose(np.diag(covariance_matrix(base, 0.25)), base * 4)
    np.testing.assert_allclose(np.diag(covariance_matrix(base, 0.0)), base * 100)
    with pytest.raises(RopnetRosError, match='variances must be 6 finite values > 0'):
        covariance_matrix(np.zeros(6))


def test_overlap_cloud(types: MessageTypes, typestore: object) -> None:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(40, 3))
    score = np.linspace(-0.5, 1.5, 40)
    score[3] = np.nan
    msg = roundtrip(
        make_overlap_cloud(points, score, np.array([0, 5, 7]), header(types), types),
        types,
        typestore,
    )
    assert msg.header.frame_id == 'lidar' and msg.header.stamp.nanosec == 250
    cloud = cloud_to_structured(msg)
    assert cloud.dtype.names == ('x', 'y', 'z', 'overlap', 'rgb', 'representative')
    assert cloud.dtype['overlap'] == np.float32 and cloud.dtype['representative'] == np.uint8
    np.testing.assert_allclose(cloud['x'], points[:, 0].astype(np.float32))
    assert cloud['overlap'].min() == 0.0 and cloud['overlap'].max() == 1.0
    assert cloud['overlap'][3] == 0.0
    np.testing.assert_array_equal(np.flatnonzero(cloud['representative']), [0, 5, 7])
    np.testing.assert_array_equal(unpack_rgb(cloud['rgb']), overlap_colormap(cloud['overlap']))
    with pytest.raises(RopnetRosError, match='must match'):
        make_overlap_cloud(points, score[:10], np.array([0]), header(types), types)
    with pytest.raises(RopnetRosError, match=r'representative_idx out of range \[0, 40\)'):
        make_overlap_cloud(points, score, np.array([40]), header(types), types)


def _pose_matrix(pose: object) -> np.ndarray:
    q = pose.orientation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = (pose.position.x, pose.position.y, pose.position.z)
    return T


def _transform_matrix(transform: object) -> np.ndarray:
    q, p = transform.rotation, transform.translation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = (p.x, p.y, p.z)
    return T


@pytest.mark.parametrize('invert_tf', [False, True])
def test_frame_outputs_are_the_base_pose(
    types: MessageTypes, typestore: object, invert_tf: bool
) -> None:
    from ropnet_ros.messages import build_frame_outputs, make_path
    from ropnet_ros.odometry import TrackResult, TrackStatus, parse_extrinsic
    from ropnet_ros.params import NodeSettings

    X = parse_extrinsic('0.5 0.0 1.0 0.0 0.2 0.3')  # T_base_sensor
    T_prev_current = make_transform((0.0, 0.0, 5.0), (0.3, 0.0, 0.0))
    T_odom_sensor = make_transform((0.0, 2.0, 10.0), (1.0, 0.2, 0.0)) @ T_prev_current
    result = TrackResult(
        T_odom_current=T_odom_sensor,
        T_prev_current=T_prev_current,
        registration=None,
        stamp_ns=3_000_000_250,
        status=TrackStatus.OK,
        dt_s=0.1,
    )
    settings = NodeSettings.from_values(
        {'base_frame': 'base_link', 'frames.invert_tf': invert_tf, 'publish_overlap_cloud': False}
    )
    stamp = types.Time(sec=3, nanosec=250)
    outputs = build_frame_outputs(
        result, np.zeros((4, 3)), stamp, 'lidar', 'lidar', settings, types, T_base_sensor=X
    )
    expected = X @ T_odom_sensor @ np.linalg.inv(X)
    odometry = roundtrip(outputs.odometry, types, typestore)
    assert odometry.header.frame_id == 'odom' and odometry.child_frame_id == 'base_link'
    np.testing.assert_allclose(_pose_matrix(odometry.pose.pose), expected, atol=1e-9)
    base_twist = se3_log(X @ T_prev_current @ np.linalg.inv(X)) / 0.1
    linear = odometry.twist.twist.linear
    np.testing.assert_allclose([linear.x, linear.y, linear.z], base_twist[:3], atol=1e-9)
    # The relative transform stays between the sensor frames.
    assert (
        outputs.relative.header.frame_id == 'lidar' and outputs.relative.child_frame_id == 'lidar'
    )
    np.testing.assert_allclose(
        _transform_matrix(outputs.relative.transform), T_prev_current, atol=1e-9
    )
    tf = outputs.tf
    if invert_tf:
        assert tf.header.frame_id == 'base_link' and tf.child_frame_id == 'odom'
        np.testing.assert_allclose(
            _transform_matrix(tf.transform), np.linalg.inv(expected), atol=1e-9
        )
    else:
        assert tf.header.frame_id == 'odom' and tf.child_frame_id == 'base_link'
        np.testing.assert_allclose(_transform_matrix(tf.transform), expected, atol=1e-9)
    np.testing.assert_allclose(_pose_matrix(outputs.pose.pose), expected, atol=1e-9)
    path = roundtrip(make_path([outputs.pose] * 2, header(types, 'odom'), types), types, typestore)
    assert path.header.frame_id == 'odom' and len(path.poses) == 2
    np.testing.assert_allclose(_pose_matrix(path.poses[1].pose), expected, atol=1e-9)
