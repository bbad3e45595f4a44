"""The oracle of the PointCloud2 fuzz tests, independent of ``ropnet_ros.pointcloud2``.

Duck-typed messages (:class:`Cloud`, :class:`Field`: any attribute may hold any value), the
message spec re-stated (:func:`reference_problem`, :func:`xyz_problem`), every value unpacked with
:mod:`struct` (:func:`reference_decode`), and the shared hypothesis profile with its
``ROPNET_FUZZ_SCALE`` (:func:`fuzz_settings`). Imported as a plain module, like ``icp_double``.
"""

from __future__ import annotations

import array
import os
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from hypothesis import HealthCheck, settings

FUZZ_SCALE = float(os.environ.get('ROPNET_FUZZ_SCALE', '1'))
settings.register_profile(
    'ropnet-fuzz',
    deadline=None,
    database=None,
    derandomize=FUZZ_SCALE == 1,
    suppress_health_check=(
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.filter_too_much,
    ),
)


def fuzz_settings(ci_examples: int) -> settings:
    """The shared fuzz profile with ``ci_examples`` scaled by ``ROPNET_FUZZ_SCALE``."""
    return settings(
        settings.get_profile('ropnet-fuzz'), max_examples=max(1, round(ci_examples * FUZZ_SCALE))
    )


UINT32_MAX = 2**32 - 1
POINT_STEP_MAX = 2**31 - 1
STRUCT_CODE = {1: 'b', 2: 'B', 3: 'h', 4: 'H', 5: 'i', 6: 'I', 7: 'f', 8: 'd'}
SIZE = {code: struct.calcsize(c) for code, c in STRUCT_CODE.items()}
NORMALS = ('normal_x', 'normal_y', 'normal_z')


@dataclass
class Field:
    """A duck-typed ``sensor_msgs/PointField``."""

    name: Any
    offset: Any
    datatype: Any
    count: Any = 1


@dataclass
class Cloud:
    """A duck-typed ``sensor_msgs/PointCloud2`` (any attribute may hold any value)."""

    height: Any
    width: Any
    fields: Any
    is_bigendian: Any
    point_step: Any
    row_step: Any
    data: Any
    is_dense: bool = True
    mutations: list[str] = field(default_factory=list)


# Oracle ----------------------------------------------------------------------------------------


def is_uint32(value: Any) -> bool:
    return (
        isinstance(value, (int, np.integer))
        and not isinstance(value, bool)
        and 0 <= int(value) <= UINT32_MAX
    )


def data_bytes(data: Any) -> bytes | None:
    """The payload a PointCloud2 ``data`` holds: bytes, ``array('B')``, uint8 array, or a list
    of byte values; None for anything else."""
    if isinstance(data, (bytes, bytearray)):
        return bytes(data)
    if isinstance(data, array.array) and data.typecode == 'B':
        return data.tobytes()
    if isinstance(data, np.ndarray) and data.dtype == np.uint8:
        return data.tobytes()
    if isinstance(data, list) and all(type(v) is int and 0 <= v <= 255 for v in data):
        return bytes(data)
    return None


def reference_problem(msg: Cloud) -> str | None:
    """Why ``msg`` is not a well-formed PointCloud2 (None when it is), from the message spec."""
    for name in ('height', 'width', 'point_step', 'row_step'):
        if not is_uint32(getattr(msg, name)):
            return f'{name} is not a uint32'
    if msg.point_step > POINT_STEP_MAX:
        return 'point_step too large'
    if not isinstance(msg.is_bigendian, (bool, int)) or msg.is_bigendian not in (0, 1):
        return 'is_bigendian is not a bool'
    if not isinstance(msg.fields, list):
        return 'fields is not a list'
    names = set()
    for f in msg.fields:
        if not isinstance(f.name, str) or not f.name or f.name in names:
            return 'bad or duplicate name'
        names.add(f.name)
        if (
            not (is_uint32(f.offset) and is_uint32(f.count))
            or f.datatype not in STRUCT_CODE
            or isinstance(f.datatype, bool)
            or f.count < 1
        ):
            return 'bad offset, count or datatype'
        if f.offset + SIZE[f.datatype] * f.count > msg.point_step:
            return 'field past point_step'
    data = data_bytes(msg.data)
    if data is None:
        return 'data is not bytes'
    if len(data) != msg.row_step * msg.height:
        return 'data length != row_step * height'
    if msg.height * msg.width and (
        msg.point_step == 0 or msg.row_step < msg.width * msg.point_step
    ):
        return 'points overlap'
    return None


def reference_decode(msg: Cloud) -> dict[str, np.ndarray]:
    """Every field of a well-formed ``msg``, unpacked value by value with ``struct``.

    Returns:
        name -> (height * width,) float64 array, or (height * width, count) for count > 1.
    """
    data = data_bytes(msg.data)
    order = '>' if msg.is_bigendian else '<'
    # An empty cloud may declare 2**32 - 1 rows of zero points.
    rows = range(msg.height) if msg.width else range(0)
    out = {}
    for f in msg.fields:
        fmt = f'{order}{f.count}{STRUCT_CODE[f.datatype]}'
        values = [
            struct.unpack_from(fmt, data, row * msg.row_step + col * msg.point_step + f.offset)
            for row in rows
            for col in range(msg.width)
        ]
        column = np.array(values, dtype=np.float64).reshape(msg.height * msg.width, f.count)
        out[f.name] = column[:, 0] if f.count == 1 else column
    return out


def xyz_problem(msg: Cloud) -> str | None:
    """Why ``cloud_to_xyz`` must refuse a well-formed ``msg`` (None when it must not)."""
    counts = {f.name: f.count for f in msg.fields}
    for name in 'xyz':
        if counts.get(name) != 1:
            return f'no coordinate {name} with count 1'
    return None
