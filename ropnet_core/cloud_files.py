"""Point clouds from and to files by extension: PLY (:mod:`ropnet_core.ply`), PCD (ASCII,
binary and binary_compressed, through ``pypcd4``), NPY or XYZ (whitespace-separated text, 3 or 6
columns), as the (N, 3) or (N, 6) array (xyz, then the normals) the registrar takes. Values are
returned as stored (NaN included), cleaning is the registrar's job.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ropnet_core.atomic import atomic_open
from ropnet_core.errors import DatasetError, InputError
from ropnet_core.ply import read_ply, write_ply

__all__ = ['CLOUD_SUFFIXES', 'cloud_format', 'read_cloud', 'write_cloud']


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


def _pcd_header_lines(raw: bytes, path: Path) -> tuple[list[str], int]:
    """A PCD file's header: its keyword lines up to and including DATA ('#' lines are
    comments) and the offset of the body."""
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
    return lines, offset


def _pcd_ascii(
    body: bytes, points: int, dtype: np.dtype, names: tuple[str, ...], path: Path
) -> np.ndarray:
    """The ``names`` columns of an ASCII PCD body of ``points`` rows of ``dtype``'s fields."""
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


def _read_pcd(path: Path) -> np.ndarray:
    """xyz (and the normals when the file has all three) of a PCD file (``pypcd4`` decodes the
    binary bodies; the header and ASCII bodies are parsed here, tolerant of extra whitespace)."""
    from pypcd4 import PointCloud
    from pypcd4.pypcd4 import MetaData

    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DatasetError(f'{path}: cannot read PCD file: {err}') from err
    lines, offset = _pcd_header_lines(raw, path)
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
        return _pcd_ascii(body, points, dtype, names, path)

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
