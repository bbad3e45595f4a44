"""ROS-free conversion between ``sensor_msgs/PointCloud2`` and numpy.

Works on any object shaped like a PointCloud2 message: rclpy's ``sensor_msgs.msg.PointCloud2``
(``data`` an ``array.array('B')``) and rosbags' deserialised messages (``data`` a numpy
``uint8`` array) alike, since only the attributes ``height``, ``width``, ``fields`` (each with
``name``, ``offset``, ``datatype``, ``count``), ``is_bigendian``, ``point_step``, ``row_step``,
``data`` and ``is_dense`` are read. Only numpy is imported.

Every PointField datatype (INT8=1 ... FLOAT64=8), arbitrary field offsets, padding inside a point
(``point_step``) and at the end of a row (``row_step``), organised clouds (``height > 1``),
big-endian data and fields with ``count > 1`` are supported; the work is vectorised through a
strided numpy structured view of the buffer.

API:
    ``cloud_to_structured(msg) -> np.ndarray``
        Structured array of shape ``(height * width,)`` with every field, native byte order,
        row-major (index ``row * width + column``). A field with ``count > 1`` has shape
        ``(count,)`` inside the record.
    ``cloud_to_xyz(msg, fields=('x', 'y', 'z'), remove_nans=True, extra=(), normals=False,
    dtype=np.float64, remove_zeros=False) -> CloudArrays``
        Points ``(N, 3)``, the requested extra fields and the indices of the kept points in the
        flat cloud. Points with a non-finite coordinate are dropped whatever ``is_dense`` says;
        with ``remove_zeros`` also points at exactly (0, 0, 0) (no return, as Ouster drivers
        write them).
    ``field_names(msg) -> list[str]``
        The field names in message order (e.g. to find a per-point time field).
    ``make_fields(dtype_spec) -> (list[FieldSpec], point_step)``
        Packed field layout for ``[(name, dtype), ...]``.
    ``structured_to_cloud_bytes(array) -> CloudBytes``
        Little-endian, packed message payload of a structured array ``(N,)`` or ``(H, W)``.
    ``to_ros_msg(array, header, msg_cls, field_cls) -> msg``
        A PointCloud2 of the given classes (rclpy's or a rosbags typestore's).
    ``pack_rgb(rgb) -> (N,) float32`` / ``unpack_rgb(packed) -> (N, 3) uint8``
        RViz's packed ``rgb`` field.
    ``overlap_colormap(score) -> (N, 3) uint8``
        Blue (0) -> cyan -> green -> yellow -> red (1) colour ramp.

Malformed messages raise :class:`ropnet_ros.errors.PointCloud2Error` (a ``ValueError``), never
another exception (property-tested in ``test/test_fuzz_pointcloud2.py``): sizes that are no
``uint32`` (negative, non-integer, ``>= 2**32``) or a ``point_step`` over 2 GiB, unknown
datatypes, counts of 0, empty, duplicate or non-string names, fields past ``point_step``,
``data`` whose length is not ``row_step * height`` or that is not bytes (``bytes``,
``array('B')``, a uint8 array or a list of byte values; other dtypes are refused, never
reinterpreted), and points that would overlap (``row_step < width * point_step``).
"""

from __future__ import annotations

import array
import dataclasses
import operator
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from ropnet_ros.errors import PointCloud2Error

__all__ = [
    'DATATYPE_TO_DTYPE',
    'CloudArrays',
    'CloudBytes',
    'FieldSpec',
    'cloud_to_structured',
    'cloud_to_xyz',
    'field_names',
    'make_fields',
    'overlap_colormap',
    'pack_rgb',
    'structured_to_cloud_bytes',
    'to_ros_msg',
    'unpack_rgb',
]

INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)

DATATYPE_TO_DTYPE: dict[int, np.dtype] = {
    INT8: np.dtype(np.int8),
    UINT8: np.dtype(np.uint8),
    INT16: np.dtype(np.int16),
    UINT16: np.dtype(np.uint16),
    INT32: np.dtype(np.int32),
    UINT32: np.dtype(np.uint32),
    FLOAT32: np.dtype(np.float32),
    FLOAT64: np.dtype(np.float64),
}
"""PointField datatype constant -> numpy scalar type (native byte order)."""

_KIND_SIZE_TO_DATATYPE: dict[tuple[str, int], int] = {
    (dt.kind, dt.itemsize): code for code, dt in DATATYPE_TO_DTYPE.items()
}

_NORMAL_FIELDS = ('normal_x', 'normal_y', 'normal_z')
_MAX_UINT32 = 2**32 - 1
_MAX_POINT_STEP = 2**31 - 1


class FieldSpec(NamedTuple):
    """One PointField: ``name``, byte ``offset`` in the point, ``datatype`` code, ``count``."""

    name: str
    offset: int
    datatype: int
    count: int


@dataclass(frozen=True)
class CloudBytes:
    """Everything a PointCloud2 message holds except its header.

    Attributes:
        fields: the point layout.
        point_step: bytes per point.
        row_step: bytes per row (``point_step * width``).
        data: ``height * row_step`` bytes, little-endian.
        height: rows (1 for an unorganised cloud).
        width: points per row.
        is_bigendian: always False.
        is_dense: True when no point has a non-finite coordinate.
    """

    fields: list[FieldSpec]
    point_step: int
    row_step: int
    data: bytes
    height: int
    width: int
    is_bigendian: bool = False
    is_dense: bool = True


@dataclass
class CloudArrays:
    """Points of a cloud as plain arrays.

    Attributes:
        points: ``(N, 3)`` coordinates (float64 or float32, as requested), metres.
        extra: field name -> ``(N,)`` array (``(N, count)`` for a field with ``count > 1``), in
            the field's own dtype.
        valid_index: ``(N,)`` int64 indices of the kept points in the flat cloud
            (``row * width + column``).
        normals: ``(N, 3)`` ``normal_x/y/z`` when requested and present, else None.
    """

    points: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    valid_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    normals: np.ndarray | None = None


def _as_int(value: Any, what: str) -> int:
    try:
        number = operator.index(value)
    except TypeError as err:
        raise PointCloud2Error(f'{what} must be an integer, got {value!r}') from err
    if number < 0:
        raise PointCloud2Error(f'{what} must be >= 0, got {number}')
    if number > _MAX_UINT32:
        raise PointCloud2Error(
            f'{what} is {number}; PointCloud2 holds it as uint32 (at most {_MAX_UINT32})'
        )
    return number


def _attribute(obj: Any, name: str, what: str) -> Any:
    try:
        return getattr(obj, name)
    except AttributeError as err:
        raise PointCloud2Error(f'{what} has no attribute {name!r}; not a PointCloud2') from err


def _read_fields(msg: Any) -> list[FieldSpec]:
    fields = _attribute(msg, 'fields', 'message')
    try:
        fields = list(fields)
    except TypeError as err:
        raise PointCloud2Error(
            f'fields must be a sequence of PointField, got {type(fields).__name__}'
        ) from err
    specs: list[FieldSpec] = []
    seen: set[str] = set()
    for i, pf in enumerate(fields):
        name = _attribute(pf, 'name', f'field {i}')
        if not isinstance(name, str):
            raise PointCloud2Error(f'field {i} name must be a string, got {name!r}')
        if not name:
            raise PointCloud2Error(f'field {i} has an empty name')
        if name in seen:
            raise PointCloud2Error(f'duplicate field name {name!r}')
        seen.add(name)
        datatype = _as_int(
            _attribute(pf, 'datatype', f'field {name!r}'), f'field {name!r} datatype'
        )
        if datatype not in DATATYPE_TO_DTYPE:
            raise PointCloud2Error(
                f'field {name!r} has unknown datatype {datatype} (valid: 1..8, INT8..FLOAT64)'
            )
        count = _as_int(_attribute(pf, 'count', f'field {name!r}'), f'field {name!r} count')
        if count < 1:
            raise PointCloud2Error(f'field {name!r} has count {count}; must be >= 1')
        offset = _as_int(_attribute(pf, 'offset', f'field {name!r}'), f'field {name!r} offset')
        specs.append(FieldSpec(name, offset, datatype, count))
    return specs


def field_names(msg: Any) -> list[str]:
    """The names of a PointCloud2's fields, in message order.

    Raises:
        PointCloud2Error: the field list is malformed.
    """
    return [spec.name for spec in _read_fields(msg)]


def _data_buffer(data: Any) -> np.ndarray:
    """``data`` as a flat uint8 array: bytes, ``array('B')``, a uint8 array or a list of bytes.

    Anything else (another dtype, a float, text) is refused rather than reinterpreted, which
    would decode garbage without an error.
    """
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            raise PointCloud2Error(f'data must hold bytes, got an array of dtype {data.dtype}')
        return np.ascontiguousarray(data).reshape(-1)
    if isinstance(data, array.array):
        if data.typecode not in ('B', 'b'):
            raise PointCloud2Error(f"data must hold bytes, got array('{data.typecode}')")
        return np.frombuffer(data, dtype=np.uint8)
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    if isinstance(data, (list, tuple)):
        if all(
            isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 0 <= v <= 255
            for v in data
        ):
            return np.array(data, dtype=np.uint8).reshape(-1)
        raise PointCloud2Error('data must be a sequence of byte values 0..255')
    raise PointCloud2Error(f'cannot read data of type {type(data).__name__}')


def _strided_view(msg: Any) -> np.ndarray:
    """Zero-copy ``(height, width)`` structured view of the message buffer, message byte order."""
    height = _as_int(_attribute(msg, 'height', 'message'), 'height')
    width = _as_int(_attribute(msg, 'width', 'message'), 'width')
    point_step = _as_int(_attribute(msg, 'point_step', 'message'), 'point_step')
    row_step = _as_int(_attribute(msg, 'row_step', 'message'), 'row_step')
    if point_step > _MAX_POINT_STEP:
        # numpy's record size is a C int; no real sensor comes near 2 GiB per point.
        raise PointCloud2Error(f'point_step {point_step} exceeds {_MAX_POINT_STEP} bytes')
    specs = _read_fields(msg)
    big_endian = _attribute(msg, 'is_bigendian', 'message')
    if not isinstance(big_endian, (bool, int, np.bool_, np.integer)) or int(big_endian) not in (
        0,
        1,
    ):
        raise PointCloud2Error(f'is_bigendian must be a bool, got {big_endian!r}')
    order = '>' if bool(big_endian) else '<'
    for spec in specs:
        end = spec.offset + DATATYPE_TO_DTYPE[spec.datatype].itemsize * spec.count
        if end > point_step:
            raise PointCloud2Error(
                f'field {spec.name!r} ends at byte {end}, past point_step {point_step}'
            )
    buf = _data_buffer(_attribute(msg, 'data', 'message'))
    if buf.size != row_step * height:
        raise PointCloud2Error(
            f'data has {buf.size} bytes; row_step * height = {row_step} * {height} = '
            f'{row_step * height}'
        )
    if height * width > 0:
        if point_step == 0:
            raise PointCloud2Error('point_step is 0 in a non-empty cloud')
        if row_step < width * point_step:
            raise PointCloud2Error(
                f'row_step {row_step} < width * point_step = {width} * {point_step}'
            )
    dtype = np.dtype(
        {
            'names': [s.name for s in specs],
            'formats': [_field_dtype(s, order) for s in specs],
            'offsets': [s.offset for s in specs],
            'itemsize': max(point_step, 1),
        }
    )
    if height * width == 0:
        return np.zeros((height, width), dtype=dtype)
    return np.ndarray(
        shape=(height, width), dtype=dtype, buffer=buf, strides=(row_step, point_step)
    )


def _field_dtype(spec: FieldSpec, order: str) -> np.dtype:
    scalar = DATATYPE_TO_DTYPE[spec.datatype].newbyteorder(order)
    return np.dtype((scalar, (spec.count,))) if spec.count > 1 else scalar


def cloud_to_structured(msg: Any) -> np.ndarray:
    """Every field of a PointCloud2 as a packed structured array.

    Args:
        msg: a PointCloud2 message (rclpy, rosbags or any object with its attributes).

    Returns:
        ``(height * width,)`` structured array in native byte order, fields in message order,
        row-major; a field with ``count > 1`` is a ``(count,)`` subarray.

    Raises:
        PointCloud2Error: the message is malformed.
    """
    view = _strided_view(msg)
    native = np.dtype(
        [(name, view.dtype.fields[name][0].newbyteorder('=')) for name in view.dtype.names or ()]
    )
    return view.reshape(-1).astype(native)


def _check_coordinates(view: np.ndarray, fields: Sequence[str]) -> None:
    """PointCloud2Error unless the (N,) record ``view`` has each of ``fields`` with count 1."""
    names = view.dtype.names or ()
    for name in fields:
        if name not in names:
            raise PointCloud2Error(f'cloud has no field {name!r}; fields: {list(names)}')
        if view.dtype.fields[name][0].shape:
            raise PointCloud2Error(f'coordinate field {name!r} must have count 1')


def _extra_names(
    extra: Sequence[str] | str, names: Sequence[str], fields: Sequence[str]
) -> Sequence[str]:
    """The extra fields asked for (``'*'``: all but coordinates and normals), each checked.

    Raises:
        PointCloud2Error: ``extra`` is a string other than ``'*'`` or names a missing field.
    """
    if isinstance(extra, str):
        if extra != '*':
            raise PointCloud2Error(f"extra must be a sequence of names or '*', got {extra!r}")
        skip = set(fields) | set(_NORMAL_FIELDS)
        extra = [n for n in names if n not in skip]
    for name in extra:
        if name not in names:
            raise PointCloud2Error(f'cloud has no extra field {name!r}; fields: {list(names)}')
    return extra


def _usable_rows(
    points: np.ndarray, normals: np.ndarray | None, remove_nans: bool, remove_zeros: bool
) -> np.ndarray:
    """(N,) bool: the rows of (N, 3) ``points`` (and normals) that :func:`cloud_to_xyz` keeps."""
    usable = np.ones(points.shape[0], dtype=bool)
    if remove_nans:
        usable = np.isfinite(points).all(axis=1)
        if normals is not None:
            usable &= np.isfinite(normals).all(axis=1)
    if remove_zeros:
        usable &= (points != 0).any(axis=1)
    return usable


def cloud_to_xyz(
    msg: Any,
    fields: Sequence[str] = ('x', 'y', 'z'),
    remove_nans: bool = True,
    extra: Sequence[str] | str = (),
    normals: bool = False,
    dtype: type | np.dtype = np.float64,
    remove_zeros: bool = False,
) -> CloudArrays:
    """Coordinates (and chosen extra fields) of a PointCloud2.

    Args:
        msg: a PointCloud2 message.
        fields: the three coordinate fields, each with ``count == 1``.
        remove_nans: drop points with a NaN/Inf coordinate (or normal, when ``normals``),
            whatever ``is_dense`` claims.
        extra: names of further fields to carry (e.g. ``('intensity', 'ring', 'time')``), or
            ``'*'`` for every field that is neither a coordinate nor a normal.
        normals: also return ``normal_x/y/z`` when the message has them.
        dtype: float64 or float32 for ``points`` and ``normals``.
        remove_zeros: drop points whose coordinates are all exactly 0: drivers of organised
            clouds (Ouster) write a beam without a return so.

    Returns:
        :class:`CloudArrays` with ``N`` points.

    Raises:
        PointCloud2Error: malformed message, a missing coordinate or extra field.
    """
    out_dtype = np.dtype(dtype)
    if out_dtype not in (np.dtype(np.float64), np.dtype(np.float32)):
        raise PointCloud2Error(f'dtype must be float32 or float64, got {out_dtype}')
    if len(fields) != 3:
        raise PointCloud2Error(f'fields must name 3 coordinates, got {tuple(fields)}')
    view = _strided_view(msg).reshape(-1)
    names = view.dtype.names or ()
    _check_coordinates(view, fields)
    # Values beyond float32 become +-inf here and are dropped below like NaN.
    with np.errstate(over='ignore', invalid='ignore'):
        points = np.stack([view[name].astype(out_dtype) for name in fields], axis=1)
        normal_array = None
        if normals and all(
            n in names and not view.dtype.fields[n][0].shape for n in _NORMAL_FIELDS
        ):
            normal_array = np.stack([view[n].astype(out_dtype) for n in _NORMAL_FIELDS], axis=1)
    extra = _extra_names(extra, names, fields)
    valid_index = np.arange(view.shape[0], dtype=np.int64)
    if remove_nans or remove_zeros:
        usable = _usable_rows(points, normal_array, remove_nans, remove_zeros)
        if not usable.all():
            valid_index = valid_index[usable]
            points = points[usable]
            normal_array = normal_array[usable] if normal_array is not None else None
    extra_arrays = {}
    for name in extra:
        column = view[name][valid_index]
        extra_arrays[name] = column.astype(column.dtype.newbyteorder('='))
    return CloudArrays(
        points=points, extra=extra_arrays, valid_index=valid_index, normals=normal_array
    )


def make_fields(dtype_spec: Sequence[tuple[str, Any]]) -> tuple[list[FieldSpec], int]:
    """Packed PointField layout for a list of named types.

    Args:
        dtype_spec: ``[(name, dtype), ...]``; a subarray dtype such as
            ``np.dtype((np.float32, 3))`` gives ``count == 3``; bool is stored as UINT8.

    Returns:
        ``(fields, point_step)``: fields at consecutive offsets and the bytes per point.

    Raises:
        PointCloud2Error: a duplicate name or a type PointField cannot hold (int64, float16...).
    """
    specs: list[FieldSpec] = []
    offset = 0
    seen: set[str] = set()
    for name, spec_dtype in dtype_spec:
        if name in seen:
            raise PointCloud2Error(f'duplicate field name {name!r}')
        seen.add(name)
        dt = np.dtype(spec_dtype)
        base, shape = (dt.base, dt.shape) if dt.shape else (dt, ())
        if len(shape) > 1:
            raise PointCloud2Error(f'field {name!r} must be a scalar or a 1-D subarray, got {dt}')
        count = int(shape[0]) if shape else 1
        kind = 'u' if base.kind == 'b' else base.kind
        datatype = _KIND_SIZE_TO_DATATYPE.get((kind, base.itemsize))
        if datatype is None:
            raise PointCloud2Error(f'field {name!r}: PointField cannot hold dtype {base}')
        specs.append(FieldSpec(str(name), offset, datatype, count))
        offset += DATATYPE_TO_DTYPE[datatype].itemsize * count
    return specs, offset


def structured_to_cloud_bytes(array_in: np.ndarray) -> CloudBytes:
    """Message payload of a structured array.

    Args:
        array_in: structured array ``(N,)`` (unorganised, ``height == 1``) or ``(H, W)``
            (organised).

    Returns:
        :class:`CloudBytes`, little-endian and packed (no padding).

    Raises:
        PointCloud2Error: not a structured array, wrong rank, or an unsupported field type.
    """
    arr = np.asarray(array_in)
    if arr.dtype.names is None:
        raise PointCloud2Error(f'expected a structured array, got dtype {arr.dtype}')
    if arr.ndim not in (1, 2):
        raise PointCloud2Error(f'expected shape (N,) or (H, W), got {arr.shape}')
    height, width = (1, arr.shape[0]) if arr.ndim == 1 else arr.shape
    specs, point_step = make_fields(
        [(name, arr.dtype.fields[name][0]) for name in arr.dtype.names]
    )
    packed = np.dtype([(s.name, _field_dtype(s, '<')) for s in specs])
    data = arr.reshape(-1).astype(packed)
    coordinates = [n for n in ('x', 'y', 'z') if n in arr.dtype.names]
    checked = coordinates or [n for n in arr.dtype.names if arr.dtype.fields[n][0].kind == 'f']
    is_dense = all(bool(np.isfinite(data[n]).all()) for n in checked)
    return CloudBytes(
        fields=specs,
        point_step=point_step,
        row_step=point_step * width,
        data=data.tobytes(),
        height=int(height),
        width=int(width),
        is_bigendian=False,
        is_dense=is_dense,
    )


def to_ros_msg(array_in: np.ndarray, header: Any, msg_cls: type, field_cls: type) -> Any:
    """Build a PointCloud2 message of the given classes.

    rosbags typestore classes are dataclasses that take every field as a keyword and ``data`` as
    a numpy ``uint8`` array; rclpy classes want ``data`` as ``array.array('B')`` (anything else
    is checked element by element, which is slow).

    Args:
        array_in: structured array ``(N,)`` or ``(H, W)``.
        header: a ``std_msgs/Header`` of the same message family as ``msg_cls``.
        msg_cls: ``sensor_msgs/msg/PointCloud2`` class (rclpy or rosbags).
        field_cls: the matching ``sensor_msgs/msg/PointField`` class.

    Returns:
        A ``msg_cls`` instance.
    """
    payload = structured_to_cloud_bytes(array_in)
    fields = [
        field_cls(name=s.name, offset=s.offset, datatype=s.datatype, count=s.count)
        for s in payload.fields
    ]
    if dataclasses.is_dataclass(msg_cls):
        data: Any = np.frombuffer(payload.data, dtype=np.uint8).copy()
    else:
        data = array.array('B', payload.data)
    return msg_cls(
        header=header,
        height=payload.height,
        width=payload.width,
        fields=fields,
        is_bigendian=payload.is_bigendian,
        point_step=payload.point_step,
        row_step=payload.row_step,
        data=data,
        is_dense=payload.is_dense,
    )


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """Pack colours into RViz's float32 ``rgb`` field (``0x00RRGGBB`` reinterpreted).

    Args:
        rgb: ``(N, 3)`` uint8 red, green, blue.

    Returns:
        ``(N,)`` float32 (never NaN: the alpha byte is 0).
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 2 or rgb.shape[1] != 3:
        raise PointCloud2Error(f'rgb must be (N, 3), got {rgb.shape}')
    channels = rgb.astype(np.uint32)
    packed = (channels[:, 0] << 16) | (channels[:, 1] << 8) | channels[:, 2]
    return packed.astype('<u4').view('<f4').astype(np.float32)


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_rgb`: ``(N,)`` float32 -> ``(N, 3)`` uint8."""
    bits = np.asarray(packed, dtype=np.float32).view(np.uint32)
    return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=-1).astype(
        np.uint8
    )


_RAMP_STOPS = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
_RAMP_COLOURS = np.array(
    [
        [0, 0, 255],  # blue: no overlap
        [0, 255, 255],  # cyan
        [0, 255, 0],  # green
        [255, 255, 0],  # yellow
        [255, 0, 0],  # red: certain overlap
    ],
    dtype=np.float64,
)


def overlap_colormap(score: np.ndarray) -> np.ndarray:
    """Colour ramp of an overlap score, blue (0) -> cyan -> green -> yellow -> red (1).

    Args:
        score: ``(N,)`` values in [0, 1]; values outside are clipped, NaN counts as 0.

    Returns:
        ``(N, 3)`` uint8 RGB.
    """
    score = np.asarray(score, dtype=np.float64)
    if score.ndim != 1:
        raise PointCloud2Error(f'score must be (N,), got {score.shape}')
    score = np.clip(np.nan_to_num(score, nan=0.0), 0.0, 1.0)
    channels = [np.interp(score, _RAMP_STOPS, _RAMP_COLOURS[:, c]) for c in range(3)]
    return np.rint(np.stack(channels, axis=1)).astype(np.uint8)
