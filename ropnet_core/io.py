"""Point clouds from and to PLY, PCD, NPY and XYZ files.

:func:`read_ply` returns the vertex element of any PLY file as arrays: xyz, the normals when the
file has ``nx ny nz``, every other scalar vertex property by name. Elements other than the
vertices (faces, Cyberware ``range_grid``, ...) are skipped, parsing their list properties where
they come before the vertices in a binary file. :func:`write_ply` writes binary little-endian
files. :func:`read_cloud` / :func:`write_cloud` read and write an (N, 3) or (N, 6) array (xyz,
then the normals) in the format named by the file's extension: PLY, PCD (ASCII, binary and
binary_compressed, through ``pypcd4``), NPY or XYZ (whitespace-separated text, 3 or 6 columns).
Only the IO lives here: values are returned as stored (NaN included), cleaning is the
registrar's job. The PLY reader and writer are in :mod:`ropnet_core.ply`, the others in
:mod:`ropnet_core.cloud_files`; this module re-exports them.
"""

from __future__ import annotations

from ropnet_core.cloud_files import CLOUD_SUFFIXES, cloud_format, read_cloud, write_cloud
from ropnet_core.ply import PlyCloud, read_ply, write_ply

__all__ = [
    'CLOUD_SUFFIXES',
    'PlyCloud',
    'cloud_format',
    'read_cloud',
    'read_ply',
    'write_cloud',
    'write_ply',
]
