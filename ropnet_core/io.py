"""Point clouds from and to PLY, PCD, NPY and XYZ files.

:func:`read_ply` returns the vertex element of any PLY file as arrays: xyz, the normals when the
file has ``nx ny nz``, every other scalar vertex property by name. Elements other than the
vertices (faces, Cyberware ``range_grid``, ...) are skipped, parsing their list properties where
they come before the vertices in a binary file. :func:`write_ply` writes binary little-endian
files. :func:`read_cloud` / :func:`write_cloud` read and write an (N, 3) or (N, 6) array (xyz,
then the normals) in the format named by the file's extension: PLY, PCD (ASCII, binary and
binary_compressed, through ``pypcd4``), NPY or XYZ (whitespace-separated text, 3 or 6 columns).
Only the IO lives here: values are returned as stored (NaN included), cleaning is the
registrar's job.
"""

from __future__ import annotations

import io
import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ropnet_core.atomic import atomic_open
from ropnet_core.errors import DatasetError, InputError

__all__ = [
    'CLOUD_SUFFIXES',
    'PlyCloud',
    'cloud_format',
    'read_cloud',
    'read_ply',
    'write_cloud',
    'write_ply',
]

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


def _read_header(handle: BinaryIO, path: Path) -> _Header:
    """Parse the header; ``handle`` is a binary file at its start."""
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
            if len(words) == 3 and words[1] in _TYPES:
                prop = _Property(words[2], _TYPES[words[1]])
            elif (
                len(words) == 5
                and words[1] == 'list'
                and words[2] in _TYPES
                and words[3] in _TYPES
            ):
                if _TYPES[words[2]][0] == 'f':
                    raise DatasetError(f'{where}: a list length must have an integer type')
                prop = _Property(words[4], _TYPES[words[3]], _TYPES[words[2]])
            else:
                raise DatasetError(
                    f'{where}: expected "property TYPE NAME" or "property list '
                    f'COUNT_TYPE ITEM_TYPE NAME" with types in {sorted(_TYPES)}'
                )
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


# --------------------------------------------------------------------------------------------
# Any supported format, by extension

CLOUD_SUFFIXES = ('.ply', '.pcd', '.npy', '.xyz')
"""File extensions :func:`read_cloud` and :func:`write_cloud` know (case-insensitive)."""
_PCD_POINT_FIELDS = ('x', 'y', 'z')
_PCD_NORMAL_FIELDS = ('normal_x', 'normal_y', 'normal_z')
_PCD_HEADER_KEYS = (
    'VERSION',
    'FIELDS',
    'SIZE',
    'TYPE',
    'COUNT',
    'WIDTH',
    'HEIGHT',
    'VIEWPOINT',
    'POINTS',
    'DATA',
)
_PCD_MAX_HEADER_BYTES = 1 << 16


def cloud_format(path: str | os.PathLike[str]) -> str:
    """The format of a cloud file from its extension: 'ply', 'pcd', 'npy' or 'xyz'.

    Raises:
        InputError: the extension is not one of :data:`CLOUD_SUFFIXES`.
    """
    suffix = Path(path).suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise InputError(
            f'{path}: unknown point cloud extension {Path(path).suffix or "(none)"!r}, '
            f'expected one of {", ".join(CLOUD_SUFFIXES)}'
        )
    return suffix[1:]


def read_cloud(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a point cloud file into the array the registrar takes.

    Args:
        path: a ``.ply`` (normals from ``nx ny nz``), ``.pcd`` (ASCII, binary or
            binary_compressed; normals from ``normal_x normal_y normal_z``), ``.npy`` ((N, 3) or
            (N, 6) numbers) or ``.xyz`` file (whitespace-separated text, 3 or 6 columns, ``#``
            comments).

    Returns:
        (N, 3) float64 xyz or (N, 6) xyz and normals, in the file's unit, as stored (NaN
        included).

    Raises:
        InputError: an unknown extension.
        DatasetError: the file is missing, unreadable or malformed, or its array has another
            shape. The message names the file.
    """
    path = Path(path)
    kind = cloud_format(path)
    if not path.exists():
        raise DatasetError(f'{path}: file does not exist')
    if not path.is_file():
        raise DatasetError(f'{path}: not a regular file')
    if kind == 'ply':
        ply = read_ply(path)
        cloud = ply.points if ply.normals is None else np.hstack([ply.points, ply.normals])
    elif kind == 'pcd':
        cloud = _read_pcd(path)
    elif kind == 'npy':
        cloud = _read_npy(path)
    else:
        cloud = _read_xyz(path)
    return np.ascontiguousarray(cloud, dtype=np.float64)


def write_cloud(path: str | os.PathLike[str], cloud: np.ndarray) -> Path:
    """Write an (N, 3) or (N, 6) cloud atomically, in the format of the extension of ``path``.

    PLY and PCD (binary) files hold float32 ``x y z`` (and ``nx ny nz`` / ``normal_x
    normal_y normal_z``); NPY files the float64 array; XYZ files one row of 3 or 6 values per
    point (``%.9g``, float32's precision).

    Args:
        path: output file; its folder must exist.
        cloud: (N, 3) xyz or (N, 6) xyz and normals.

    Returns:
        ``path``.

    Raises:
        InputError: an unknown extension, or ``cloud`` is not an (N, 3) / (N, 6) real array.
        DatasetError: the file cannot be written.
    """
    path = Path(path)
    kind = cloud_format(path)
    cloud = np.asarray(cloud)
    if cloud.ndim != 2 or cloud.shape[1] not in (3, 6):
        raise InputError(f'cloud must be (N, 3) or (N, 6), got {cloud.shape}')
    if not (np.issubdtype(cloud.dtype, np.floating) or np.issubdtype(cloud.dtype, np.integer)):
        raise InputError(f'cloud must be numeric, got dtype {cloud.dtype}')
    if kind == 'ply':
        return write_ply(path, cloud[:, :3], cloud[:, 3:] if cloud.shape[1] == 6 else None)
    try:
        with atomic_open(path) as handle:
            if kind == 'pcd':
                _write_pcd(handle, cloud)
            elif kind == 'npy':
                np.save(handle, cloud.astype(np.float64), allow_pickle=False)
            else:
                np.savetxt(handle, cloud, fmt='%.9g')
    except OSError as err:
        raise DatasetError(f'{path}: cannot write {kind.upper()} file: {err}') from err
    return path


def _read_npy(path: Path) -> np.ndarray:
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise DatasetError(f'{path}: not a readable NPY array: {_one_line(err)}') from err
    if not isinstance(array, np.ndarray) or not (
        np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)
    ):
        raise DatasetError(f'{path}: NPY array must hold real numbers, got dtype {array.dtype}')
    if array.ndim != 2 or array.shape[1] not in (3, 6):
        raise DatasetError(f'{path}: NPY array must be (N, 3) or (N, 6), got {array.shape}')
    return array


def _read_xyz(path: Path) -> np.ndarray:
    try:
        text = path.read_text(encoding='ascii')
    except UnicodeDecodeError as err:
        raise DatasetError(f'{path}: XYZ file is not ASCII text') from err
    except OSError as err:
        raise DatasetError(f'{path}: cannot read XYZ file: {err}') from err
    try:
        table = _text_table(text)
    except ValueError as err:
        raise DatasetError(f'{path}: malformed XYZ rows: {_one_line(err)}') from err
    if table.size == 0:
        return np.zeros((0, 3))
    if table.shape[1] not in (3, 6):
        raise DatasetError(f'{path}: XYZ rows must have 3 or 6 values, got {table.shape[1]}')
    return table


def _text_table(text: str) -> np.ndarray:
    """Whitespace-separated numbers, one row per line, ``#`` comments; (0, 0) when empty."""
    if not any(line.strip() and not line.lstrip().startswith('#') for line in text.splitlines()):
        return np.zeros((0, 0))
    return np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2, comments='#')


def _one_line(err: BaseException) -> str:
    """The first line of an error's text (third-party messages can span many)."""
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__


def _read_pcd(path: Path) -> np.ndarray:
    """xyz (and the normals when the file has all three) of a PCD file (``pypcd4`` decodes the
    binary bodies; the header and ASCII bodies are parsed here, tolerant of extra whitespace)."""
    from pypcd4 import PointCloud
    from pypcd4.pypcd4 import MetaData

    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DatasetError(f'{path}: cannot read PCD file: {err}') from err

    # Header: keyword lines up to and including DATA; '#' lines are comments.
    lines: list[str] = []
    offset = 0
    while True:
        end = raw.find(b'\n', offset)
        if end < 0 or end > _PCD_MAX_HEADER_BYTES:
            raise DatasetError(f'{path}: not a PCD file (no DATA line in its header)')
        try:
            line = raw[offset:end].decode('ascii').strip()
        except UnicodeDecodeError as err:
            raise DatasetError(f'{path}: not a PCD file (its header is not ASCII text)') from err
        offset = end + 1
        if not line or line.startswith('#'):
            continue
        keyword = line.split()[0].upper()
        if keyword not in _PCD_HEADER_KEYS:
            raise DatasetError(f'{path}: not a PCD file (unknown header line {line[:40]!r})')
        lines.append(line)
        if keyword == 'DATA':
            break
    try:
        metadata = MetaData.parse_header(lines)
    except ValueError as err:  # pydantic's ValidationError is a ValueError
        raise DatasetError(f'{path}: malformed PCD header: {_pcd_header_problem(err)}') from err
    fields = metadata.fields
    if not len(fields) == len(metadata.size) == len(metadata.type) == len(metadata.count):
        raise DatasetError(f'{path}: PCD header FIELDS, SIZE, TYPE and COUNT differ in length')
    try:
        dtype = metadata.build_dtype().newbyteorder('<')
    except KeyError as err:
        raise DatasetError(f'{path}: PCD header has an unknown TYPE / SIZE pair {err}') from err
    single = {name for name, count in zip(fields, metadata.count) if count == 1}
    missing = [name for name in _PCD_POINT_FIELDS if name not in single]
    if missing:
        raise DatasetError(f'{path}: PCD file has no field {", ".join(missing)}')
    names = _PCD_POINT_FIELDS + (
        _PCD_NORMAL_FIELDS if all(n in single for n in _PCD_NORMAL_FIELDS) else ()
    )
    body = raw[offset:]
    points = metadata.points

    if metadata.data.value == 'ascii':
        try:
            table = _text_table(body.decode('ascii'))
        except (UnicodeDecodeError, ValueError) as err:
            raise DatasetError(f'{path}: malformed ASCII PCD data: {_one_line(err)}') from err
        rows = 0 if table.size == 0 else table.shape[0]
        if rows != points:
            raise DatasetError(f'{path}: PCD header declares {points} points, the data has {rows}')
        if points and table.shape[1] != len(dtype.names):
            raise DatasetError(
                f'{path}: ASCII PCD rows have {table.shape[1]} values, the header declares '
                f'{len(dtype.names)}'
            )
        if not points:
            return np.zeros((0, len(names)))
        return table[:, [dtype.names.index(name) for name in names]]

    if metadata.data.value == 'binary' and len(body) < points * dtype.itemsize:
        raise DatasetError(
            f'{path}: PCD data is truncated: {points} points of {dtype.itemsize} bytes declared, '
            f'{len(body)} bytes found'
        )
    header = ('\n'.join(lines) + '\n').encode('ascii')
    try:
        records = PointCloud.from_fileobj(io.BytesIO(header + body)).pc_data
    except Exception as err:  # lzf, struct and numpy raise various types on bad data
        raise DatasetError(
            f'{path}: cannot decode {metadata.data.value} PCD data: {_one_line(err)}'
        ) from err
    if len(records) != points:
        raise DatasetError(f'{path}: PCD data is truncated: {points} points declared')
    return np.stack([np.asarray(records[name], dtype=np.float64) for name in names], axis=1)


def _pcd_header_problem(err: ValueError) -> str:
    """One line from pypcd4's header validation error: 'field: problem; ...'."""
    details = getattr(err, 'errors', None)
    if callable(details):
        return '; '.join(
            f'{".".join(str(part) for part in item["loc"]) or "header"}: {item["msg"]}'
            for item in details()
        )
    return _one_line(err)


def _write_pcd(handle: BinaryIO, cloud: np.ndarray) -> None:
    """A binary PCD of float32 fields x y z (normal_x normal_y normal_z)."""
    from pypcd4 import Encoding, PointCloud

    names = _PCD_POINT_FIELDS + (_PCD_NORMAL_FIELDS if cloud.shape[1] == 6 else ())
    pcd = PointCloud.from_points(
        np.ascontiguousarray(cloud, dtype=np.float32), names, [np.float32] * len(names)
    )
    pcd.save(handle, encoding=Encoding.BINARY)
