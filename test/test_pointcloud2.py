"""Tests of ropnet_ros.pointcloud2: every datatype, layouts, byte orders, rclpy and rosbags."""

from __future__ import annotations

import array
import struct
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from ropnet_ros.errors import PointCloud2Error
from ropnet_ros.pointcloud2 import (
    DATATYPE_TO_DTYPE,
    FieldSpec,
    cloud_to_structured,
    cloud_to_xyz,
    field_names,
    make_fields,
    overlap_colormap,
    pack_rgb,
    structured_to_cloud_bytes,
    to_ros_msg,
    unpack_rgb,
)

# PointField constants from sensor_msgs/msg/PointField.msg.
ALL_DTYPES = [
    (np.int8, 1),
    (np.uint8, 2),
    (np.int16, 3),
    (np.uint16, 4),
    (np.int32, 5),
    (np.uint32, 6),
    (np.float32, 7),
    (np.float64, 8),
]


def fake_msg(
    fields: list[tuple[str, int, int, int]],
    data: bytes,
    *,
    height: int = 1,
    width: int,
    point_step: int,
    row_step: int | None = None,
    is_bigendian: bool = False,
    is_dense: bool = True,
) -> SimpleNamespace:
    """A duck-typed PointCloud2 built by hand."""
    return SimpleNamespace(
        height=height,
        width=width,
        is_bigendian=is_bigendian,
        point_step=point_step,
        row_step=point_step * width if row_step is None else row_step,
        data=data,
        is_dense=is_dense,
        fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
    )


def msg_from_bytes(array_in: np.ndarray) -> SimpleNamespace:
    payload = structured_to_cloud_bytes(array_in)
    return fake_msg(
        [tuple(f) for f in payload.fields],
        payload.data,
        height=payload.height,
        width=payload.width,
        point_step=payload.point_step,
        row_step=payload.row_step,
        is_dense=payload.is_dense,
    )


def random_xyz_cloud(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    arr = np.zeros(
        n,
        dtype=[
            ('x', np.float32),
            ('y', np.float32),
            ('z', np.float32),
            ('intensity', np.float32),
            ('ring', np.uint16),
            ('time', np.float64),
        ],
    )
    for name in ('x', 'y', 'z', 'intensity'):
        arr[name] = rng.normal(size=n)
    arr['ring'] = rng.integers(0, 64, size=n)
    arr['time'] = rng.uniform(0, 0.1, size=n)
    return arr


@pytest.mark.parametrize(('dtype', 'expected_code'), ALL_DTYPES)
def test_round_trip_every_datatype(dtype: type, expected_code: int) -> None:
    info = np.iinfo(dtype) if np.dtype(dtype).kind in 'iu' else np.finfo(dtype)
    arr = np.zeros(
        5, dtype=[('x', np.float32), ('y', np.float32), ('z', np.float32), ('value', dtype)]
    )
    arr['x'] = np.arange(5)
    arr['value'] = np.array(
        [info.min, info.max, 0, 1, info.max // 2 if np.dtype(dtype).kind in 'iu' else 0.5],
        dtype=dtype,
    )
    payload = structured_to_cloud_bytes(arr)
    assert payload.fields[3] == FieldSpec('value', 12, expected_code, 1)
    assert payload.point_step == 12 + np.dtype(dtype).itemsize
    back = cloud_to_structured(msg_from_bytes(arr))
    assert back.dtype['value'] == np.dtype(dtype)
    assert DATATYPE_TO_DTYPE[expected_code] == np.dtype(dtype)
    np.testing.assert_array_equal(back['value'], arr['value'])
    np.testing.assert_array_equal(back['x'], arr['x'])


def test_padding_in_point_and_row() -> None:
    # x at 0, y at 4, z at 8, 4 padding bytes, intensity at 16, 4 more; rows padded by 8 bytes.
    point_step, width, height = 24, 3, 2
    row_step = point_step * width + 8
    buf = bytearray(b'\xaa' * row_step * height)
    expected = []
    for r in range(height):
        for c in range(width):
            p = (float(r), float(c), float(r * 10 + c), float(100 + r * width + c))
            base = r * row_step + c * point_step
            struct.pack_into('<fff', buf, base, *p[:3])
            struct.pack_into('<f', buf, base + 16, p[3])
            expected.append(p)
    fields = [('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1), ('intensity', 16, 7, 1)]
    msg = fake_msg(
        fields, bytes(buf), height=height, width=width, point_step=point_step, row_step=row_step
    )
    arr = cloud_to_structured(msg)
    assert arr.shape == (height * width,)
    got = np.stack([arr[n] for n in ('x', 'y', 'z', 'intensity')], axis=1)
    np.testing.assert_array_equal(got, np.array(expected, dtype=np.float32))
    xyz = cloud_to_xyz(msg, extra=('intensity',))
    np.testing.assert_array_equal(xyz.points, np.array(expected)[:, :3])
    np.testing.assert_array_equal(xyz.valid_index, np.arange(6))


def test_unaligned_offsets_and_field_order() -> None:
    # A float64 at an odd offset and fields listed out of offset order.
    point_step = 1 + 8 + 4 + 4 + 4
    values = [(7, 1.5, 1.0, 2.0, 3.0), (9, -2.25, 4.0, 5.0, 6.0)]
    data = b''.join(struct.pack('<Bdfff', *v) for v in values)
    fields = [('z', 17, 7, 1), ('flag', 0, 2, 1), ('t', 1, 8, 1), ('x', 9, 7, 1), ('y', 13, 7, 1)]
    msg = fake_msg(fields, data, width=2, point_step=point_step)
    arr = cloud_to_structured(msg)
    assert arr.dtype.names == ('z', 'flag', 't', 'x', 'y')
    np.testing.assert_array_equal(arr['t'], [1.5, -2.25])
    np.testing.assert_array_equal(arr['flag'], [7, 9])
    np.testing.assert_array_equal(cloud_to_xyz(msg).points, [[1, 2, 3], [4, 5, 6]])


def test_organised_cloud_round_trip() -> None:
    arr = random_xyz_cloud(12).reshape(3, 4)
    payload = structured_to_cloud_bytes(arr)
    assert (payload.height, payload.width) == (3, 4)
    assert payload.row_step == 4 * payload.point_step
    back = cloud_to_structured(msg_from_bytes(arr))
    assert back.shape == (12,)
    for name in arr.dtype.names:
        np.testing.assert_array_equal(back[name], arr.reshape(-1)[name])


def test_big_endian_by_hand() -> None:
    points = [(1.0, -2.0, 3.5, 70000, -5, 2.0**40), (4.0, 5.0, -6.25, 1, 300, -1e-3)]
    data = b''.join(struct.pack('>fffIhd', *p) for p in points)
    fields = [
        ('x', 0, 7, 1),
        ('y', 4, 7, 1),
        ('z', 8, 7, 1),
        ('id', 12, 6, 1),
        ('ring', 16, 3, 1),
        ('time', 18, 8, 1),
    ]
    msg = fake_msg(fields, data, width=2, point_step=26, is_bigendian=True)
    arr = cloud_to_structured(msg)
    assert all(arr.dtype[n].isnative for n in arr.dtype.names)
    np.testing.assert_array_equal(arr['id'], [70000, 1])
    np.testing.assert_array_equal(arr['ring'], [-5, 300])
    np.testing.assert_array_equal(arr['time'], [2.0**40, -1e-3])
    xyz = cloud_to_xyz(msg, extra=('id', 'time'))
    np.testing.assert_array_equal(xyz.points, [[1, -2, 3.5], [4, 5, -6.25]])
    assert xyz.extra['id'].dtype.isnative
    np.testing.assert_array_equal(xyz.extra['id'], [70000, 1])


def test_count_greater_than_one() -> None:
    data = b''.join(
        struct.pack('<fff4H', *p) for p in [(1, 2, 3, 10, 11, 12, 13), (4, 5, 6, 20, 21, 22, 23)]
    )
    fields = [('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1), ('hist', 12, 4, 4)]
    msg = fake_msg(fields, data, width=2, point_step=20)
    arr = cloud_to_structured(msg)
    assert arr['hist'].shape == (2, 4)
    np.testing.assert_array_equal(arr['hist'], [[10, 11, 12, 13], [20, 21, 22, 23]])
    xyz = cloud_to_xyz(msg, extra=('hist',))
    assert xyz.extra['hist'].shape == (2, 4)
    back = structured_to_cloud_bytes(arr)
    assert back.fields[3] == FieldSpec('hist', 12, 4, 4)
    assert back.data == data


def test_nan_and_inf_removed_whatever_is_dense() -> None:
    arr = random_xyz_cloud(6)
    arr['x'][1] = np.nan
    arr['z'][4] = np.inf
    arr['intensity'][2] = np.nan  # not a coordinate: the point stays
    msg = msg_from_bytes(arr)
    assert msg.is_dense is False
    msg.is_dense = True  # a lying driver
    xyz = cloud_to_xyz(msg, extra=('intensity', 'ring'))
    np.testing.assert_array_equal(xyz.valid_index, [0, 2, 3, 5])
    assert np.isfinite(xyz.points).all()
    np.testing.assert_array_equal(xyz.extra['ring'], arr['ring'][[0, 2, 3, 5]])
    kept = cloud_to_xyz(msg, remove_nans=False)
    assert kept.points.shape == (6, 3)
    assert np.isnan(kept.points[1, 0])


def test_zero_points_removed_on_request_with_their_extras() -> None:
    arr = random_xyz_cloud(5)
    for name in 'xyz':
        arr[name][3] = 0.0  # an Ouster beam without a return
    arr['x'][1] = 0.0  # one zero coordinate is a real point
    msg = msg_from_bytes(arr)
    assert field_names(msg) == list(arr.dtype.names)
    assert cloud_to_xyz(msg).points.shape == (5, 3)
    xyz = cloud_to_xyz(msg, extra=('ring',), remove_zeros=True)
    np.testing.assert_array_equal(xyz.valid_index, [0, 1, 2, 4])
    np.testing.assert_array_equal(xyz.extra['ring'], arr['ring'][[0, 1, 2, 4]])
    arr['y'][0] = np.nan
    both = cloud_to_xyz(msg_from_bytes(arr), remove_zeros=True)
    np.testing.assert_array_equal(both.valid_index, [1, 2, 4])
    kept_nan = cloud_to_xyz(msg_from_bytes(arr), remove_nans=False, remove_zeros=True)
    assert kept_nan.points.shape == (4, 3)


def test_extra_all_dtype_and_normals() -> None:
    arr = np.zeros(
        3,
        dtype=[
            ('x', 'f4'),
            ('y', 'f4'),
            ('z', 'f4'),
            ('normal_x', 'f4'),
            ('normal_y', 'f4'),
            ('normal_z', 'f4'),
            ('intensity', 'f4'),
            ('ring', 'u2'),
            ('time', 'f8'),
        ],
    )
    arr['normal_z'] = 1.0
    arr['normal_x'][2] = np.nan
    arr['ring'] = [1, 2, 3]
    msg = msg_from_bytes(arr)
    out = cloud_to_xyz(msg, extra='*', normals=True, dtype=np.float32)
    assert out.points.dtype == np.float32
    assert sorted(out.extra) == ['intensity', 'ring', 'time']
    assert out.normals is not None and out.normals.shape == (2, 3)
    np.testing.assert_array_equal(out.extra['ring'], [1, 2])
    assert out.extra['ring'].dtype == np.uint16
    no_normals = cloud_to_xyz(msg_from_bytes(random_xyz_cloud(3)), normals=True)
    assert no_normals.normals is None


def test_custom_coordinate_fields() -> None:
    arr = np.zeros(2, dtype=[('a', 'f8'), ('b', 'f8'), ('c', 'i4')])
    arr['a'], arr['b'], arr['c'] = [1, 2], [3, 4], [5, 6]
    out = cloud_to_xyz(msg_from_bytes(arr), fields=('a', 'b', 'c'))
    np.testing.assert_array_equal(out.points, [[1, 3, 5], [2, 4, 6]])


def test_empty_cloud() -> None:
    arr = random_xyz_cloud(0)
    payload = structured_to_cloud_bytes(arr)
    assert payload.data == b'' and payload.width == 0
    out = cloud_to_xyz(msg_from_bytes(arr))
    assert out.points.shape == (0, 3) and out.valid_index.shape == (0,)


def test_make_fields() -> None:
    fields, step = make_fields(
        [
            ('x', np.float32),
            ('y', np.float32),
            ('z', np.float32),
            ('rgb', np.float32),
            ('flag', np.bool_),
            ('hist', np.dtype((np.int16, 3))),
        ]
    )
    assert step == 16 + 1 + 6
    assert fields[3] == FieldSpec('rgb', 12, 7, 1)
    assert fields[4] == FieldSpec('flag', 16, 2, 1)
    assert fields[5] == FieldSpec('hist', 17, 3, 3)
    with pytest.raises(PointCloud2Error, match='cannot hold dtype int64'):
        make_fields([('x', np.int64)])
    with pytest.raises(PointCloud2Error, match="duplicate field name 'x'"):
        make_fields([('x', np.float32), ('x', np.float32)])


def test_structured_to_cloud_bytes_converts_big_endian_input() -> None:
    arr = np.array([(1.0, 2.0, 3.0)], dtype=[('x', '>f4'), ('y', '>f4'), ('z', '>f4')])
    payload = structured_to_cloud_bytes(arr)
    assert payload.is_bigendian is False
    assert payload.data == struct.pack('<fff', 1, 2, 3)
    with pytest.raises(PointCloud2Error, match='expected a structured array'):
        structured_to_cloud_bytes(np.zeros((3, 3), np.float32))
    with pytest.raises(PointCloud2Error, match=r'expected shape \(N,\) or \(H, W\)'):
        structured_to_cloud_bytes(np.zeros((1, 1, 1), dtype=arr.dtype))


GOOD_FIELDS = [('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1)]


@pytest.mark.parametrize(
    ('msg', 'match'),
    [
        (
            fake_msg(
                [('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 10, 7, 1)],
                bytes(24),
                width=2,
                point_step=12,
            ),
            "field 'z' ends at byte 14, past point_step 12",
        ),
        (
            fake_msg(GOOD_FIELDS, bytes(20), width=2, point_step=12),
            r'data has 20 bytes; row_step \* height = 24 \* 1 = 24',
        ),
        (
            fake_msg(GOOD_FIELDS, bytes(24), width=2, point_step=12, row_step=10, height=1),
            'data has 24 bytes',
        ),
        (
            fake_msg(GOOD_FIELDS, bytes(20), width=2, point_step=12, row_step=20),
            r'row_step 20 < width \* point_step',
        ),
        (
            fake_msg(
                [('x', 0, 7, 1), ('y', 4, 9, 1), ('z', 8, 7, 1)], bytes(12), width=1, point_step=12
            ),
            "field 'y' has unknown datatype 9",
        ),
        (
            fake_msg(
                [('x', 0, 7, 1), ('x', 4, 7, 1), ('z', 8, 7, 1)], bytes(12), width=1, point_step=12
            ),
            "duplicate field name 'x'",
        ),
        (fake_msg([('x', 0, 7, 0)], bytes(12), width=1, point_step=12), "'x' has count 0"),
        (fake_msg([('', 0, 7, 1)], bytes(12), width=1, point_step=12), 'empty name'),
        (fake_msg(GOOD_FIELDS, bytes(0), width=2, point_step=0, row_step=0), 'past point_step 0'),
        (
            fake_msg(GOOD_FIELDS, bytes(12), width=-1, point_step=12, row_step=12),
            'width must be >= 0',
        ),
        (
            fake_msg(GOOD_FIELDS, bytes(12), width=1.5, point_step=12, row_step=12),
            'width must be an integer',
        ),
    ],
)
def test_malformed_messages_raise(msg: Any, match: str) -> None:
    with pytest.raises(PointCloud2Error, match=match):
        cloud_to_structured(msg)


def test_missing_coordinates_and_extras_raise() -> None:
    arr = np.zeros(2, dtype=[('x', 'f4'), ('y', 'f4'), ('intensity', 'f4')])
    msg = msg_from_bytes(arr)
    with pytest.raises(PointCloud2Error, match="cloud has no field 'z'"):
        cloud_to_xyz(msg)
    with pytest.raises(PointCloud2Error, match="no extra field 'ring'"):
        cloud_to_xyz(msg, fields=('x', 'y', 'intensity'), extra=('ring',))
    with pytest.raises(PointCloud2Error, match='must be float32 or float64'):
        cloud_to_xyz(msg, fields=('x', 'y', 'intensity'), dtype=np.int32)
    vec = np.zeros(2, dtype=[('x', 'f4', (2,)), ('y', 'f4'), ('z', 'f4')])
    with pytest.raises(PointCloud2Error, match="coordinate field 'x' must have count 1"):
        cloud_to_xyz(msg_from_bytes(vec))


def test_point_cloud2_error_is_value_error() -> None:
    assert issubclass(PointCloud2Error, ValueError)


def test_rclpy_message_round_trip() -> None:
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    arr = random_xyz_cloud(50, seed=3)
    header = Header(stamp=Time(sec=12, nanosec=34), frame_id='lidar')
    msg = to_ros_msg(arr, header, PointCloud2, PointField)
    assert isinstance(msg, PointCloud2)
    assert isinstance(msg.data, array.array) and len(msg.data) == 50 * msg.point_step
    assert msg.header.frame_id == 'lidar' and msg.header.stamp.nanosec == 34
    assert [f.name for f in msg.fields] == list(arr.dtype.names)
    assert msg.fields[4].datatype == PointField.UINT16
    back = cloud_to_structured(msg)
    for name in arr.dtype.names:
        np.testing.assert_array_equal(back[name], arr[name])
    # Serialise through rclpy and read again, as a subscriber would.
    from rclpy.serialization import deserialize_message, serialize_message

    received = deserialize_message(serialize_message(msg), PointCloud2)
    np.testing.assert_array_equal(
        cloud_to_xyz(received).points, np.stack([arr['x'], arr['y'], arr['z']], 1)
    )


def test_rosbags_message_round_trip() -> None:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    cloud_cls = ts.types['sensor_msgs/msg/PointCloud2']
    field_cls = ts.types['sensor_msgs/msg/PointField']
    header = ts.types['std_msgs/msg/Header'](
        stamp=ts.types['builtin_interfaces/msg/Time'](sec=5, nanosec=6), frame_id='velo'
    )
    arr = random_xyz_cloud(20, seed=4).reshape(4, 5)
    msg = to_ros_msg(arr, header, cloud_cls, field_cls)
    assert isinstance(msg.data, np.ndarray) and msg.data.dtype == np.uint8
    assert (msg.height, msg.width) == (4, 5)
    raw = ts.serialize_cdr(msg, cloud_cls.__msgtype__)
    received = ts.deserialize_cdr(raw, cloud_cls.__msgtype__)
    assert received.header.frame_id == 'velo'
    back = cloud_to_structured(received)
    for name in arr.dtype.names:
        np.testing.assert_array_equal(back[name], arr.reshape(-1)[name])
    out = cloud_to_xyz(received, extra=('time',))
    np.testing.assert_array_equal(out.extra['time'], arr.reshape(-1)['time'])


def test_pack_rgb_round_trip_and_layout() -> None:
    rgb = np.array(
        [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255], [1, 2, 3]], dtype=np.uint8
    )
    packed = pack_rgb(rgb)
    assert packed.dtype == np.float32 and packed.shape == (5,)
    assert not np.isnan(packed).any()
    np.testing.assert_array_equal(packed.view(np.uint32)[:3], [0xFF0000, 0x00FF00, 0x0000FF])
    np.testing.assert_array_equal(unpack_rgb(packed), rgb)
    with pytest.raises(PointCloud2Error, match=r'rgb must be \(N, 3\)'):
        pack_rgb(np.zeros((2, 4), np.uint8))


def test_overlap_colormap() -> None:
    colours = overlap_colormap(np.array([0.0, 0.5, 1.0, -1.0, 2.0, np.nan]))
    assert colours.dtype == np.uint8 and colours.shape == (6, 3)
    np.testing.assert_array_equal(colours[0], [0, 0, 255])
    np.testing.assert_array_equal(colours[1], [0, 255, 0])
    np.testing.assert_array_equal(colours[2], [255, 0, 0])
    np.testing.assert_array_equal(colours[3], colours[0])
    np.testing.assert_array_equal(colours[4], colours[2])
    np.testing.assert_array_equal(colours[5], colours[0])
    ramp = overlap_colormap(np.linspace(0, 1, 101)).astype(int)
    assert np.all(np.diff(ramp[:, 0]) >= 0) and np.all(np.diff(ramp[:, 2]) <= 0)
    with pytest.raises(PointCloud2Error, match=r'score must be \(N,\)'):
        overlap_colormap(np.zeros((2, 2)))


def test_large_cloud_is_vectorised() -> None:
    import time

    arr = random_xyz_cloud(300_000, seed=5)
    msg = msg_from_bytes(arr)
    start = time.perf_counter()
    out = cloud_to_xyz(msg, extra=('intensity',))
    elapsed = time.perf_counter() - start
    assert out.points.shape == (300_000, 3)
    assert elapsed < 1.0
