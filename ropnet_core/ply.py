"""PLY point clouds: the vertex element of ASCII and binary files, binary little-endian output.

:func:`read_ply` returns the vertex element of any PLY file as arrays: xyz, the normals when the
file has ``nx ny nz``, every other scalar vertex property by name. Elements other than the
vertices (faces, Cyberware ``range_grid``, ...) are skipped, parsing their list properties where
they come before the vertices in a binary file. :func:`write_ply` writes binary little-endian
files. Values are returned as stored (NaN included).
"""

from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ropnet_core.atomic import atomic_open
from ropnet_core.errors import DatasetError, InputError

__all__ = ['PlyCloud', 'read_ply', 'write_ply']


_TYPES = {
    'char': 'i1',
    'int8': 'i1',
    'uchar': 'u1',
    'uint8': 'u1',
    'short': 'i2',
    'int16': 'i2',
    'ushort': 'u2',
    'uint16': 'u2',
    'int': 'i4',
    'int32': 'i4',
    'uint': 'u4',
    'uint32': 'u4',
    'float': 'f4',
    'float32': 'f4',
    'double': 'f8',
    'float64': 'f8',
}
"""PLY type name -> numpy type code (without byte order)."""
_STRUCT_CODES = {
    'i1': 'b',
    'u1': 'B',
    'i2': 'h',
    'u2': 'H',
    'i4': 'i',
    'u4': 'I',
    'f4': 'f',
    'f8': 'd',
}
_FORMATS = {'ascii': '', 'binary_little_endian': '<', 'binary_big_endian': '>'}
"""PLY format -> numpy byte-order prefix ('' for ASCII)."""
_MAX_HEADER_BYTES = 1 << 20
_END_HEADER = re.compile(rb'\nend_header[ \t]*\r?\n')
_POINT_NAMES = ('x', 'y', 'z')
_NORMAL_NAMES = ('nx', 'ny', 'nz')


@dataclass(frozen=True, eq=False)
class PlyCloud:
    """The vertex element of a PLY file.

    Attributes:
        points: (N, 3) float64 xyz, in the file's unit.
        normals: (N, 3) float64 ``nx ny nz`` as stored (not renormalised), or None when the file
            has no normals.
        extra: every other scalar vertex property, name -> (N,) array of its declared type
            (e.g. ``intensity``, ``red``); vertex list properties are skipped.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class _Property:
    name: str
    dtype: str
    """numpy type code of the value (of the items, for a list)."""
    count_dtype: str | None = None
    """numpy type code of a list's length; None for a scalar property."""


@dataclass(frozen=True)
class _Element:
    name: str
    count: int
    properties: tuple[_Property, ...]

    @property
    def has_lists(self) -> bool:
        return any(p.count_dtype is not None for p in self.properties)


@dataclass(frozen=True)
class _Header:
    order: str
    """'' (ASCII), '<' or '>'."""
    elements: tuple[_Element, ...]
    size: int
    """Bytes up to and including the line break after ``end_header``."""


def read_ply(path: str | os.PathLike[str]) -> PlyCloud:
    """Read the vertices of a PLY file.

    Args:
        path: an ASCII or binary (little or big endian) PLY file with a ``vertex`` element
            holding at least the scalar properties ``x y z``.

    Returns:
        The vertices; see :class:`PlyCloud`.

    Raises:
        DatasetError: the file is missing or unreadable, its header is malformed (no ``ply``
            magic, unknown format or type, no ``end_header``, no vertex element, no x/y/z), or
            its data is truncated or not numeric. The message names the file.
    """
    path = Path(path)
    try:
        with path.open('rb') as handle:
            header = _read_header(handle, path)
            vertex_index = next(
                (i for i, e in enumerate(header.elements) if e.name == 'vertex'), None
            )
            if vertex_index is None:
                raise DatasetError(f'{path}: PLY header declares no vertex element')
            vertex = header.elements[vertex_index]
            before = header.elements[:vertex_index]
            scalar_names = {p.name for p in vertex.properties if p.count_dtype is None}
            missing = [name for name in _POINT_NAMES if name not in scalar_names]
            if missing:
                raise DatasetError(
                    f'{path}: PLY vertex element has no scalar property {", ".join(missing)}'
                )
            if header.order and not any(e.has_lists for e in before):
                # Fixed-size records before the vertices: read exactly the vertex bytes.
                skip = sum(e.count * _scalar_dtype(e, header.order).itemsize for e in before)
                handle.seek(header.size + skip)
                body = handle.read(
                    vertex.count * _scalar_dtype(vertex, header.order).itemsize
                    if not vertex.has_lists
                    else -1
                )
                before = ()
            else:
                handle.seek(header.size)
                body = handle.read()
    except FileNotFoundError as err:
        raise DatasetError(f'{path}: PLY file does not exist') from err
    except OSError as err:
        raise DatasetError(f'{path}: cannot read PLY file: {err}') from err

    if header.order:
        values = _binary_vertices(body, before, vertex, header.order, path)
    else:
        values = _ascii_vertices(body, before, vertex, path)
    return _cloud(values, vertex)


def write_ply(
    path: str | os.PathLike[str],
    points: np.ndarray,
    normals: np.ndarray | None = None,
    dtype: str = 'float32',
) -> Path:
    """Write a point cloud as a binary little-endian PLY file, atomically.

    Args:
        path: output file; its folder must exist.
        points: (N, 3) xyz.
        normals: (N, 3) normals written as ``nx ny nz``, or None.
        dtype: 'float32' (PLY ``float``) or 'float64' (PLY ``double``) for every property.

    Returns:
        ``path``.

    Raises:
        InputError: ``points``/``normals`` have the wrong shape or are not numeric, or
            ``dtype`` is not one of the two.
        DatasetError: the file cannot be written.
    """
    path = Path(path)
    if dtype not in ('float32', 'float64'):
        raise InputError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    columns = {'points': points} if normals is None else {'points': points, 'normals': normals}
    arrays = []
    for name, array in columns.items():
        array = np.asarray(array)
        if array.ndim != 2 or array.shape[1] != 3:
            raise InputError(f'{name} must be (N, 3), got {array.shape}')
        if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
            raise InputError(f'{name} must be numeric, got dtype {array.dtype}')
        arrays.append(array)
    if len(arrays) == 2 and arrays[1].shape != arrays[0].shape:
        raise InputError(f'normals {arrays[1].shape} must match points {arrays[0].shape}')
    names = _POINT_NAMES + (_NORMAL_NAMES if len(arrays) == 2 else ())
    ply_type = 'float' if dtype == 'float32' else 'double'
    header = ''.join(
        [
            'ply\n',
            'format binary_little_endian 1.0\n',
            'comment ropnet_ros\n',
            f'element vertex {arrays[0].shape[0]}\n',
            *(f'property {ply_type} {name}\n' for name in names),
            'end_header\n',
        ]
    )
    body = np.ascontiguousarray(np.concatenate(arrays, axis=1), dtype='<' + _TYPES[ply_type])

    try:
        with atomic_open(path) as file:
            file.write(header.encode('ascii'))
            file.write(body.tobytes())
    except OSError as err:
        raise DatasetError(f'{path}: cannot write PLY file: {err}') from err
    return path


# --------------------------------------------------------------------------------------------
# Header


def _header_lines(handle: BinaryIO, path: Path) -> tuple[list[str], int]:
    """The header's lines after ``ply`` and its size in bytes (up to and including the line
    break after ``end_header``); ``handle`` is a binary file at its start."""
    raw = handle.read(65536)
    if not raw.startswith(b'ply') or raw[3:4] not in (b'\n', b'\r'):
        raise DatasetError(f'{path}: not a PLY file (it does not start with "ply")')
    match = _END_HEADER.search(raw)
    while match is None and len(raw) < _MAX_HEADER_BYTES:
        chunk = handle.read(65536)
        if not chunk:
            break
        raw += chunk
        match = _END_HEADER.search(raw)
    if match is None:
        raise DatasetError(f'{path}: PLY header has no end_header line')
    end, size = match.start(), match.end()
    try:
        lines = raw[:end].decode('ascii').splitlines()[1:]
    except UnicodeDecodeError as err:
        raise DatasetError(f'{path}: PLY header is not ASCII text') from err
    return lines, size


def _parse_property(words: list[str], where: str) -> _Property:
    """A ``property TYPE NAME`` or ``property list COUNT_TYPE ITEM_TYPE NAME`` line's words."""
    if len(words) == 3 and words[1] in _TYPES:
        return _Property(words[2], _TYPES[words[1]])
    if len(words) == 5 and words[1] == 'list' and words[2] in _TYPES and words[3] in _TYPES:
        if _TYPES[words[2]][0] == 'f':
            raise DatasetError(f'{where}: a list length must have an integer type')
        return _Property(words[4], _TYPES[words[3]], _TYPES[words[2]])
    raise DatasetError(
        f'{where}: expected "property TYPE NAME" or "property list '
        f'COUNT_TYPE ITEM_TYPE NAME" with types in {sorted(_TYPES)}'
    )


def _read_header(handle: BinaryIO, path: Path) -> _Header:
    """Parse the header; ``handle`` is a binary file at its start."""
    lines, size = _header_lines(handle, path)
    order: str | None = None
    elements: list[_Element] = []
    properties: list[_Property] = []

    def close_element() -> None:
        if elements:
            last = elements.pop()
            elements.append(_Element(last.name, last.count, tuple(properties)))

    for number, line in enumerate(lines, start=2):
        words = line.split()
        if not words or words[0] in ('comment', 'obj_info'):
            continue
        where = f'{path}: PLY header line {number} ({line.strip()!r})'
        if words[0] == 'format':
            if len(words) != 3 or words[1] not in _FORMATS:
                raise DatasetError(f'{where}: unknown format, expected one of {sorted(_FORMATS)}')
            if words[2] != '1.0':
                raise DatasetError(f'{where}: unsupported PLY version {words[2]}')
            order = _FORMATS[words[1]]
        elif words[0] == 'element':
            if len(words) != 3 or not words[2].isdigit():
                raise DatasetError(f'{where}: expected "element NAME COUNT" with COUNT >= 0')
            if any(e.name == words[1] for e in elements):
                raise DatasetError(f'{where}: element {words[1]!r} declared twice')
            close_element()
            elements.append(_Element(words[1], int(words[2]), ()))
            properties = []
        elif words[0] == 'property':
            if not elements:
                raise DatasetError(f'{where}: property before any element')
            prop = _parse_property(words, where)
            if any(p.name == prop.name for p in properties):
                raise DatasetError(f'{where}: property {prop.name!r} declared twice')
            properties.append(prop)
        else:
            raise DatasetError(f'{where}: unknown header keyword {words[0]!r}')
    close_element()
    if order is None:
        raise DatasetError(f'{path}: PLY header has no format line')
    return _Header(order, tuple(elements), size)


def _scalar_dtype(element: _Element, order: str) -> np.dtype:
    """Structured dtype of an element's records when it has no list properties."""
    return np.dtype([(p.name, order + p.dtype) for p in element.properties])


# --------------------------------------------------------------------------------------------
# Data


def _ascii_vertices(
    body: bytes, before: tuple[_Element, ...], vertex: _Element, path: Path
) -> dict[str, np.ndarray]:
    """Scalar vertex properties of an ASCII body (one element instance per line)."""
    skip = sum(e.count for e in before)
    try:
        text = body.decode('ascii')
    except UnicodeDecodeError as err:
        raise DatasetError(f'{path}: ASCII PLY data holds non-ASCII bytes') from err
    lines = [line for line in text.splitlines() if line.strip()]
    rows = lines[skip : skip + vertex.count]
    if len(rows) < vertex.count:
        raise DatasetError(
            f'{path}: PLY data is truncated: {vertex.count} vertices declared, {len(rows)} found'
        )
    scalars = [p for p in vertex.properties if p.count_dtype is None]
    if vertex.count == 0:
        return {p.name: np.zeros(0, p.dtype) for p in scalars}
    if not vertex.has_lists:
        try:
            table = np.loadtxt(rows, dtype=np.float64, ndmin=2)
        except ValueError as err:
            raise DatasetError(f'{path}: malformed ASCII vertex data: {err}') from err
        if table.shape[1] != len(vertex.properties):
            raise DatasetError(
                f'{path}: ASCII vertex rows have {table.shape[1]} values, the '
                f'header declares {len(vertex.properties)} properties'
            )
        return {p.name: table[:, i].astype(p.dtype) for i, p in enumerate(vertex.properties)}

    # Vertex list properties (rare): tokenise each row to find the scalars.
    values: dict[str, list[float]] = {p.name: [] for p in scalars}
    for number, row in enumerate(rows):
        words = row.split()
        position = 0
        try:
            for prop in vertex.properties:
                if prop.count_dtype is None:
                    values[prop.name].append(float(words[position]))
                    position += 1
                else:
                    position += 1 + int(words[position])
        except (IndexError, ValueError) as err:
            raise DatasetError(f'{path}: malformed ASCII vertex row {number}: {row!r}') from err
        if position != len(words):
            raise DatasetError(
                f'{path}: ASCII vertex row {number} has {len(words)} values, expected {position}'
            )
    return {p.name: np.asarray(values[p.name]).astype(p.dtype) for p in scalars}


def _binary_vertices(
    body: bytes, before: tuple[_Element, ...], vertex: _Element, order: str, path: Path
) -> dict[str, np.ndarray]:
    """Scalar vertex properties of a binary body that starts with the elements ``before``."""
    offset = 0
    for element in before:
        _, offset = _binary_element(body, offset, element, order, path)
    records, _ = _binary_element(body, offset, vertex, order, path)
    return {p.name: records[p.name] for p in vertex.properties if p.count_dtype is None}


def _binary_element(
    body: bytes, offset: int, element: _Element, order: str, path: Path
) -> tuple[np.ndarray, int]:
    """(structured array of the element's scalar properties, offset just after it)."""
    truncated = f'{path}: PLY data is truncated in element {element.name!r}'
    if not element.has_lists:
        dtype = _scalar_dtype(element, order)
        end = offset + element.count * dtype.itemsize
        if end > len(body):
            raise DatasetError(truncated)
        if dtype.itemsize == 0:  # an element without properties holds no bytes
            return np.zeros(element.count, dtype), end
        return np.frombuffer(body, dtype, element.count, offset), end
    if element.count == 0:
        return np.zeros(0, _scalar_dtype(_scalars_only(element), order)), offset

    # Fast path: every record has the list lengths of the first one (e.g. triangles).
    layout = []
    lengths: dict[str, int] = {}
    position = offset
    for index, prop in enumerate(element.properties):
        if prop.count_dtype is None:
            layout.append((prop.name, order + prop.dtype))
            position += np.dtype(prop.dtype).itemsize
            continue
        size = np.dtype(prop.count_dtype).itemsize
        if position + size > len(body):
            raise DatasetError(truncated)
        length = int(np.frombuffer(body, order + prop.count_dtype, 1, position)[0])
        lengths[f'#count{index}'] = length
        layout += [
            (f'#count{index}', order + prop.count_dtype),
            (f'#items{index}', order + prop.dtype, (max(length, 0),)),
        ]
        position += size + max(length, 0) * np.dtype(prop.dtype).itemsize
    dtype = np.dtype(layout)
    end = offset + element.count * dtype.itemsize
    if end <= len(body) and min(lengths.values()) >= 0:
        records = np.frombuffer(body, dtype, element.count, offset)
        # Record i is read right when records before it were uniform, so its length field
        # is the true one: all lengths equal to the first ones <=> the layout holds.
        if all((records[name] == length).all() for name, length in lengths.items()):
            return records, end
    return _binary_element_slow(body, offset, element, order, path)


def _scalars_only(element: _Element) -> _Element:
    return _Element(
        element.name, element.count, tuple(p for p in element.properties if p.count_dtype is None)
    )


def _binary_element_slow(
    body: bytes, offset: int, element: _Element, order: str, path: Path
) -> tuple[np.ndarray, int]:
    """Record by record, for lists of varying lengths (e.g. a range grid's 0 or 1 index)."""
    scalars = _scalars_only(element)
    out = np.zeros(element.count, _scalar_dtype(scalars, order))
    codes = [
        (
            p,
            struct.Struct(
                ('<' if order == '<' else '>') + _STRUCT_CODES[p.count_dtype or p.dtype]
            ),
        )
        for p in element.properties
    ]
    try:
        for record in range(element.count):
            for prop, code in codes:
                value = code.unpack_from(body, offset)[0]
                offset += code.size
                if prop.count_dtype is None:
                    out[prop.name][record] = value
                else:
                    if value < 0:
                        raise DatasetError(
                            f'{path}: negative list length in element {element.name!r}'
                        )
                    offset += value * np.dtype(prop.dtype).itemsize
    except struct.error as err:
        raise DatasetError(f'{path}: PLY data is truncated in element {element.name!r}') from err
    if offset > len(body):
        raise DatasetError(f'{path}: PLY data is truncated in element {element.name!r}')
    return out, offset


def _cloud(values: dict[str, np.ndarray], vertex: _Element) -> PlyCloud:
    """Split the vertex properties (x, y, z among them) into points, normals and the rest."""

    def stack(names: tuple[str, ...]) -> np.ndarray:
        return np.stack([np.asarray(values[name], dtype=np.float64) for name in names], axis=1)

    has_normals = all(name in values for name in _NORMAL_NAMES)
    used = _POINT_NAMES + (_NORMAL_NAMES if has_normals else ())
    return PlyCloud(
        points=stack(_POINT_NAMES).reshape(vertex.count, 3),
        normals=stack(_NORMAL_NAMES).reshape(vertex.count, 3) if has_normals else None,
        extra={
            name: np.array(value, dtype=value.dtype.newbyteorder('='))
            for name, value in values.items()
            if name not in used
        },
    )
