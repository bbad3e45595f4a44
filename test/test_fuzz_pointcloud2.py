"""Property-based fuzzing of the PointCloud2 converter (``ropnet_ros.pointcloud2``).

Messages are drawn from a valid layout (every datatype, padding in points and rows, organised
clouds, both byte orders) filled with nasty values (NaN/Inf everywhere, all points identical,
collinear, random bytes), then damaged by zero or more mutations: offsets past ``point_step``,
``row_step``/``data`` length mismatches, zero width or height, unknown datatypes, duplicate or
empty names, huge declared sizes with tiny data, non-integer sizes, foreign ``data`` types.

The oracle (``pointcloud2_oracle``) is independent of the converter: :func:`reference_problem`
re-states when a message is malformed and :func:`reference_decode` unpacks every value with
:mod:`struct`. The converter must raise :class:`PointCloud2Error` exactly when the message is
malformed (never any other exception) and otherwise return exactly the reference values, with
only finite points.

Example counts: ``ROPNET_FUZZ_SCALE`` (default 1, the CI counts below, derandomised) multiplies
them; ``benchmarks/fuzz_long.py`` runs the large count once with random seeds.
"""

from __future__ import annotations

import array
import struct
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st
from pointcloud2_oracle import (
    NORMALS,
    SIZE,
    STRUCT_CODE,
    UINT32_MAX,
    Cloud,
    Field,
    data_bytes,
    fuzz_settings,
    is_uint32,
    reference_decode,
    reference_problem,
    xyz_problem,
)
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import PointCloud2, PointField

from ropnet_ros.errors import PointCloud2Error
from ropnet_ros.pointcloud2 import cloud_to_structured, cloud_to_xyz

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


# Strategies ------------------------------------------------------------------------------------

NASTY_VALUES = np.array(
    [
        0.0,
        -0.0,
        1.0,
        -1.0,
        np.nan,
        np.inf,
        -np.inf,
        1e-45,
        3.4e38,
        3.5e38,
        1e300,
        -1e300,
        2.0**31,
        -(2.0**31) - 1,
        2.0**64,
        0.25,
    ]
)
"""Values around the edges of every datatype (float32 overflow, denormals, int wrap)."""
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


@st.composite
def layouts(draw: st.DrawFn) -> tuple[list[Field], int]:
    """Valid fields (x, y, z first, in any type, then extras) and the point_step."""
    coordinate_type = draw(st.sampled_from([7, 7, 8, 1, 2, 3, 4, 5, 6]))
    names = ['x', 'y', 'z']
    if draw(st.booleans()):
        names += list(NORMALS)
    names += draw(
        st.lists(
            st.sampled_from(['intensity', 'ring', 'time', 'rgb', 'label']), max_size=3, unique=True
        )
    )
    if draw(st.booleans()):
        names = draw(st.permutations(names))
    fields, offset = [], 0
    for name in names:
        datatype = coordinate_type if name in 'xyz' else draw(st.integers(1, 8))
        count = 1 if name in 'xyz' or name in NORMALS else draw(st.sampled_from([1, 1, 2, 3]))
        offset += draw(st.sampled_from([0, 0, 0, 1, 3]))  # unaligned fields are legal
        fields.append(Field(name, offset, datatype, count))
        offset += SIZE[datatype] * count
    point_step = offset + draw(st.sampled_from([0, 0, 1, 4, 16]))
    return fields, point_step


def _encode(value: float, datatype: int) -> Any:
    """``value`` as the Python number ``struct`` packs for ``datatype`` (ints wrap like C)."""
    if datatype in (7, 8):
        return float(value)
    bits = SIZE[datatype] * 8
    number = int(value) if np.isfinite(value) and abs(value) < 2**62 else 0
    number %= 2**bits
    if datatype in (1, 3, 5) and number >= 2 ** (bits - 1):
        number -= 2**bits
    return number


def _pack(
    fields: list[Field],
    point_step: int,
    rows: list[list[dict[str, list[float]]]],
    row_step: int,
    big_endian: bool,
) -> bytes:
    order = '>' if big_endian else '<'
    data = bytearray(row_step * len(rows))
    for r, row in enumerate(rows):
        for c, point in enumerate(row):
            for f in fields:
                values = [_encode(v, f.datatype) for v in point[f.name]]
                if f.datatype == 7:
                    # struct refuses floats beyond float32; numpy rounds them to +-inf.
                    with np.errstate(over='ignore'):
                        values = np.asarray(values, dtype=np.float32).tolist()
                packed = struct.pack(f'{order}{f.count}{STRUCT_CODE[f.datatype]}', *values)
                start = r * row_step + c * point_step + f.offset
                data[start : start + len(packed)] = packed
    return bytes(data)


@st.composite
def point_values(
    draw: st.DrawFn, fields: list[Field], num_points: int
) -> list[dict[str, list[float]]]:
    """Per-point values by content mode: nasty values, NaN/Inf everywhere, all points
    identical, collinear, or small quarter-step numbers."""
    mode = draw(st.sampled_from(['nasty', 'nan_everywhere', 'identical', 'collinear', 'small']))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    base = draw(FLOATS)
    direction = np.array([draw(FLOATS) for _ in range(3)])
    points = []
    for i in range(num_points):
        point = {}
        for f in fields:
            if mode == 'nasty':
                values = np.where(
                    rng.random(f.count) < 0.5,
                    rng.choice(NASTY_VALUES, f.count),
                    rng.normal(0, 10.0 ** rng.integers(-3, 40), f.count),
                )
            elif mode == 'nan_everywhere':
                values = rng.choice([np.nan, np.inf, -np.inf, np.nan, 0.5], f.count)
            elif mode == 'identical':
                values = np.full(f.count, base)
            elif mode == 'collinear' and f.name in 'xyz':
                with np.errstate(all='ignore'):
                    values = np.array([direction['xyz'.index(f.name)] * i])
            else:
                values = rng.integers(-100, 100, f.count) / 4
            point[f.name] = [float(v) for v in values]
        points.append(point)
    return points


MUTATIONS = (
    'offset_past_step',
    'row_step_short',
    'row_step_long',
    'data_truncated',
    'data_extended',
    'data_empty',
    'zero_width',
    'zero_height',
    'unknown_datatype',
    'duplicate_name',
    'empty_name',
    'count_zero',
    'huge_declared',
    'huge_count',
    'point_step_zero',
    'point_step_small',
    'negative_size',
    'float_size',
    'huge_int',
    'bigendian_flip',
    'drop_field',
    'foreign_data',
    'fields_not_list',
    'name_not_str',
    'random_field',
)


def _mutate(draw: st.DrawFn, msg: Cloud, mutation: str) -> Cloud:
    fields = [replace(f) for f in msg.fields] if isinstance(msg.fields, list) else msg.fields
    msg = replace(msg, fields=fields, mutations=msg.mutations + [mutation])
    has_fields = isinstance(fields, list) and bool(fields)
    pick = draw(st.integers(0, len(fields) - 1)) if has_fields else 0
    if mutation in FIELD_MUTATIONS:
        _mutate_field(draw, msg, fields, pick, mutation)
    else:
        _mutate_layout(draw, msg, mutation)
    return msg


FIELD_MUTATIONS = frozenset(
    {
        'offset_past_step',
        'unknown_datatype',
        'duplicate_name',
        'empty_name',
        'count_zero',
        'huge_count',
        'huge_int',
        'drop_field',
        'name_not_str',
        'random_field',
    }
)


def _mutate_field(draw: st.DrawFn, msg: Cloud, fields: Any, pick: int, mutation: str) -> None:
    """The mutations of field ``pick`` (``fields`` is the mutated message's list)."""
    has_fields = isinstance(fields, list) and bool(fields)
    if mutation == 'offset_past_step' and has_fields:
        fields[pick].offset = (
            msg.point_step + draw(st.integers(-3, 64)) if is_uint32(msg.point_step) else 5
        )
    elif mutation == 'unknown_datatype' and has_fields:
        fields[pick].datatype = draw(st.sampled_from([0, 9, 10, 255, 2**31, -1]))
    elif mutation == 'duplicate_name' and has_fields:
        fields.append(replace(fields[pick]))
    elif mutation == 'empty_name' and has_fields:
        fields[pick].name = ''
    elif mutation == 'count_zero' and has_fields:
        fields[pick].count = 0
    elif mutation == 'huge_count' and has_fields:
        fields[pick].count = draw(st.sampled_from([2**20, 2**31, UINT32_MAX, 2**40]))
    elif mutation == 'huge_int' and has_fields:
        setattr(fields[pick], draw(st.sampled_from(['offset', 'count', 'datatype'])), 2**70)
    elif mutation == 'drop_field' and has_fields:
        del fields[pick]
    elif mutation == 'name_not_str' and has_fields:
        fields[pick].name = draw(st.sampled_from([None, 3, b'x']))
    elif mutation == 'random_field' and isinstance(fields, list):
        fields.append(
            Field(
                draw(st.text(max_size=4)),
                draw(st.integers(0, 80)),
                draw(st.integers(-1, 10)),
                draw(st.integers(-1, 4)),
            )
        )


def _mutate_layout(draw: st.DrawFn, msg: Cloud, mutation: str) -> None:
    """The mutations of the message's sizes, steps, data and flags."""
    data = data_bytes(msg.data)
    if mutation == 'row_step_short' and is_uint32(msg.row_step):
        msg.row_step = max(0, msg.row_step - draw(st.integers(1, 32)))
    elif mutation == 'row_step_long' and is_uint32(msg.row_step):
        msg.row_step += draw(st.integers(1, 32))
    elif mutation == 'data_truncated' and data is not None:
        msg.data = data[: draw(st.integers(0, max(0, len(data) - 1)))]
    elif mutation == 'data_extended' and data is not None:
        msg.data = data + bytes(draw(st.integers(1, 40)))
    elif mutation == 'data_empty':
        msg.data = b''
    elif mutation == 'zero_width':
        msg.width = 0
    elif mutation == 'zero_height':
        msg.height = 0
    elif mutation == 'huge_declared':
        setattr(
            msg,
            draw(st.sampled_from(['height', 'width', 'row_step', 'point_step'])),
            draw(st.sampled_from([2**16, 2**31 - 1, 2**31, UINT32_MAX, 2**32, 2**64])),
        )
    elif mutation == 'point_step_zero':
        msg.point_step = 0
    elif mutation == 'point_step_small' and is_uint32(msg.point_step):
        msg.point_step = max(0, msg.point_step - draw(st.integers(1, 8)))
    elif mutation == 'negative_size':
        setattr(
            msg,
            draw(st.sampled_from(['height', 'width', 'row_step', 'point_step'])),
            draw(st.integers(-(2**33), -1)),
        )
    elif mutation == 'float_size':
        setattr(
            msg,
            draw(st.sampled_from(['height', 'width', 'row_step', 'point_step'])),
            draw(st.sampled_from([1.0, np.nan, np.inf, 2.5, '3', None])),
        )
    elif mutation == 'bigendian_flip':
        msg.is_bigendian = draw(st.sampled_from([not msg.is_bigendian, 'yes', None, 2]))
    elif mutation == 'foreign_data':
        msg.data = draw(
            st.sampled_from(
                [
                    None,
                    'abc',
                    [1, 2, 300],
                    np.zeros(4, dtype=object),
                    3.5,
                    np.zeros(len(data or b'') // 4, dtype=np.float32),
                    [0] * len(data or b''),
                ]
            )
        )
    elif mutation == 'fields_not_list':
        msg.fields = draw(st.sampled_from([None, 7, 'xyz']))


@st.composite
def clouds(draw: st.DrawFn, max_mutations: int = 3) -> Cloud:
    """A PointCloud2 from a valid layout and nasty values, with 0..max_mutations mutations."""
    fields, point_step = draw(layouts())
    height = draw(st.sampled_from([1, 1, 1, 2, 3, 0]))
    width = draw(st.integers(0, 12))
    row_step = width * point_step + draw(st.sampled_from([0, 0, 3, 8]))
    big_endian = draw(st.booleans())
    if draw(st.integers(0, 9)) == 0:
        data = draw(st.binary(min_size=row_step * height, max_size=row_step * height))
    else:
        values = draw(point_values(fields, height * width))
        rows = [values[r * width : (r + 1) * width] for r in range(height)]
        data = _pack(fields, point_step, rows, row_step, big_endian)
    msg = Cloud(
        height=height,
        width=width,
        fields=fields,
        is_bigendian=big_endian,
        point_step=point_step,
        row_step=row_step,
        data=data,
    )
    for mutation in draw(st.lists(st.sampled_from(MUTATIONS), max_size=max_mutations)):
        msg = _mutate(draw, msg, mutation)
    return msg


# Properties ------------------------------------------------------------------------------------


def check_structured(msg: Any, reference: Cloud) -> None:
    """``cloud_to_structured`` raises PointCloud2Error iff malformed, else the exact values."""
    problem = reference_problem(reference)
    event(f'malformed: {problem}' if problem else 'well-formed')
    if problem is not None:
        with pytest.raises(PointCloud2Error):
            cloud_to_structured(msg)
        return
    out = cloud_to_structured(msg)
    event('well-formed, empty' if out.size == 0 else 'well-formed, with points')
    expected = reference_decode(reference)
    assert out.shape == (reference.height * reference.width,)
    assert list(out.dtype.names or ()) == [f.name for f in reference.fields]
    for name, values in expected.items():
        np.testing.assert_array_equal(out[name].astype(np.float64), values, err_msg=name)


def check_xyz(msg: Any, reference: Cloud, dtype: type) -> None:
    """``cloud_to_xyz`` raises PointCloud2Error iff it must, else the finite points exactly."""
    problem = reference_problem(reference) or xyz_problem(reference)
    if problem is not None:
        with pytest.raises(PointCloud2Error):
            cloud_to_xyz(msg, normals=True, dtype=dtype)
        return
    out = cloud_to_xyz(msg, normals=True, dtype=dtype)
    values = reference_decode(reference)
    with np.errstate(over='ignore'):
        points = np.stack([values[n] for n in 'xyz'], axis=1).astype(dtype)
        has_normals = all(
            any(f.name == n and f.count == 1 for f in reference.fields) for n in NORMALS
        )
        normals = (
            np.stack([values[n] for n in NORMALS], axis=1).astype(dtype) if has_normals else None
        )
    keep = np.isfinite(points).all(axis=1)
    if normals is not None:
        keep &= np.isfinite(normals).all(axis=1)
    assert out.points.dtype == dtype and out.points.shape == (int(keep.sum()), 3)
    assert np.isfinite(out.points).all()
    np.testing.assert_array_equal(out.points, points[keep])
    np.testing.assert_array_equal(out.valid_index, np.flatnonzero(keep))
    if normals is None:
        assert out.normals is None
    else:
        np.testing.assert_array_equal(out.normals, normals[keep])


@pytest.mark.slow
@fuzz_settings(900)
@given(msg=clouds(), dtype=st.sampled_from([np.float32, np.float64]))
def test_converter_raises_only_its_error_and_decodes_exactly(msg: Cloud, dtype: type) -> None:
    check_structured(msg, msg)
    check_xyz(msg, msg, dtype)


@fuzz_settings(300)
@given(msg=clouds(max_mutations=0))
def test_nasty_but_well_formed_clouds_give_only_finite_points(msg: Cloud) -> None:
    assert reference_problem(msg) is None
    out = cloud_to_xyz(msg, normals=True, dtype=np.float32)
    assert np.isfinite(out.points).all()
    assert out.points.shape[0] <= msg.height * msg.width


def _rclpy_message(msg: Cloud) -> PointCloud2 | None:
    """The rclpy message of ``msg``; None when rclpy's field types cannot hold it.

    Built with ``check_fields=True``: what a subscription delivers always fits the types.
    """
    try:
        fields = [
            PointField(
                name=f.name, offset=f.offset, datatype=f.datatype, count=f.count, check_fields=True
            )
            for f in msg.fields
        ]
        return PointCloud2(
            height=msg.height,
            width=msg.width,
            fields=fields,
            is_bigendian=msg.is_bigendian,
            point_step=msg.point_step,
            row_step=msg.row_step,
            data=array.array('B', msg.data),
            is_dense=msg.is_dense,
            check_fields=True,
        )
    except (AssertionError, AttributeError, TypeError, ValueError, OverflowError):
        return None


def _rosbags_message(msg: Cloud) -> Any:
    """``msg`` serialised to CDR and read back as a rosbags message."""
    types = TYPESTORE.types
    header = types['std_msgs/msg/Header'](
        stamp=types['builtin_interfaces/msg/Time'](sec=1, nanosec=2), frame_id='f'
    )
    fields = [
        types['sensor_msgs/msg/PointField'](
            name=f.name, offset=f.offset, datatype=f.datatype, count=f.count
        )
        for f in msg.fields
    ]
    message = types['sensor_msgs/msg/PointCloud2'](
        header=header,
        height=msg.height,
        width=msg.width,
        fields=fields,
        is_bigendian=msg.is_bigendian,
        point_step=msg.point_step,
        row_step=msg.row_step,
        data=np.frombuffer(data_bytes(msg.data), dtype=np.uint8),
        is_dense=True,
    )
    raw = TYPESTORE.serialize_cdr(message, 'sensor_msgs/msg/PointCloud2')
    return TYPESTORE.deserialize_cdr(raw, 'sensor_msgs/msg/PointCloud2')


@fuzz_settings(300)
@given(msg=clouds(max_mutations=2))
def test_rclpy_and_rosbags_messages_behave_like_the_reference(msg: Cloud) -> None:
    rclpy_msg = _rclpy_message(msg)
    if rclpy_msg is None:
        event('rclpy cannot hold it')
        return  # rclpy refuses to build it; such a message never reaches the node
    # rclpy converts some foreign data (a list of ints) to bytes: judge what it holds.
    reference = replace(msg, data=rclpy_msg.data.tobytes(), is_bigendian=rclpy_msg.is_bigendian)
    check_structured(rclpy_msg, reference)
    check_xyz(rclpy_msg, reference, np.float32)
    check_xyz(_rosbags_message(reference), reference, np.float32)


@pytest.mark.parametrize('mutation', MUTATIONS)
def test_every_mutation_is_refused_or_decoded_exactly(mutation: str) -> None:
    # Each mutation on its own, on one fixed well-formed cloud: deterministic coverage of every
    # branch of the strategy above, whatever hypothesis draws.
    @settings(settings.get_profile('ropnet-fuzz'), max_examples=5)
    @given(data=st.data())
    def run(data: st.DataObject) -> None:
        msg = data.draw(clouds(max_mutations=0))
        msg = _mutate(data.draw, msg, mutation)
        check_structured(msg, msg)
        check_xyz(msg, msg, np.float64)

    run()


def test_object_free_errors_for_hand_made_cases() -> None:
    # Regressions found by the fuzzer: these raised TypeError/ValueError before.
    good = Cloud(
        height=1,
        width=1,
        fields=[Field(n, 4 * i, 7) for i, n in enumerate('xyz')],
        is_bigendian=False,
        point_step=12,
        row_step=12,
        data=bytes(12),
    )
    cases = {
        'data must hold bytes': replace(good, data=np.zeros(12, dtype=object)),
        'fields must be a sequence': replace(good, fields=None),
        'point_step .* exceeds': replace(good, width=0, row_step=0, data=b'', point_step=2**31),
        'height is .* uint32': replace(good, height=2**40, width=0, row_step=0, data=b''),
        "field 0 has no attribute 'name'": replace(good, fields=[object()]),
        'is_bigendian must be a bool': replace(good, is_bigendian='no'),
    }
    for match, msg in cases.items():
        with pytest.raises(PointCloud2Error, match=match):
            cloud_to_xyz(msg)
