"""Voxel grids of point clouds: the automatic voxel edge and voxel downsampling (numpy)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ropnet_core.errors import InputError

__all__ = ['VoxelGrid', 'auto_voxel_size', 'voxel_downsample']

_EXTENT_SAMPLE = 8192
"""Points (evenly strided) used to measure a cloud's robust extent."""
_EXTENT_QUANTILES = (0.01, 0.99)
_DENSE_CELLS_PER_POINT = 4
"""Voxel grids of up to this many cells per point (or 2^20) use an occupancy table, not a sort."""


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    """Result of :func:`voxel_downsample`.

    Attributes:
        points: (D, 3) float64 mean of the points of each occupied voxel (m).
        normals: (D, 3) float64 mean normal of each voxel (not normalised), or None.
        counts: (D,) float64 total weight (number of points) of each voxel.
        point_voxel: (N,) int64 voxel of each input point.
        first_point: (D,) int64 one input point of each voxel.
    """

    points: np.ndarray
    normals: np.ndarray | None
    counts: np.ndarray
    point_voxel: np.ndarray
    first_point: np.ndarray


def auto_voxel_size(xyz: np.ndarray, fraction: float) -> float:
    """Voxel edge as ``fraction`` of the diagonal of the cloud's 1 %-99 % quantile box (m).

    The quantile box ignores stray far points; it is measured on at most 8192 evenly strided
    points, so the result scales and shifts exactly with the cloud.

    Raises:
        InputError: the points all coincide.
    """
    step = max(1, xyz.shape[0] // _EXTENT_SAMPLE)
    subset = xyz[::step]
    low, high = np.quantile(subset, _EXTENT_QUANTILES, axis=0)
    diagonal = float(np.linalg.norm(high - low))
    if diagonal <= 0:
        diagonal = float(np.linalg.norm(np.ptp(xyz, axis=0)))
    if not diagonal > 0:
        raise InputError('all points of the cloud coincide')
    return diagonal * fraction


def _voxel_keys(xyz: np.ndarray, voxel_size: float) -> tuple[np.ndarray, int]:
    """Key (N,) int64 of each point's voxel in a grid anchored below the cloud, and the cells.

    Raises:
        InputError: the voxel is too small for the cloud's extent (keys would overflow).
    """
    # Column by column: reductions over axis 0 of an (N, 3) array are several times slower.
    # Every coordinate is >= half a voxel above the origin, so truncation is the floor.
    cells = [
        ((xyz[:, i] - (xyz[:, i].min() - 0.5 * voxel_size)) * (1.0 / voxel_size)).astype(np.int64)
        for i in range(3)
    ]
    dims = [int(c.max()) + 1 for c in cells]
    if float(dims[0]) * float(dims[1]) * float(dims[2]) >= 2.0**62:
        raise InputError(
            f'voxel size {voxel_size:g} m is too small for the extent {np.ptp(xyz, axis=0)} m'
        )
    keys = cells[0] + dims[0] * (cells[1] + dims[1] * cells[2])
    return keys, dims[0] * dims[1] * dims[2]


def _number_by_table(keys: np.ndarray, num_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Voxel (N,) of each point and one point (D,) of each voxel, in key order: O(N + cells)."""
    occupied = np.zeros(num_cells, dtype=bool)
    occupied[keys] = True
    voxel_of_cell = np.cumsum(occupied) - 1
    point_voxel = voxel_of_cell[keys]
    num_voxels = int(voxel_of_cell[-1]) + 1
    first_point = np.empty(num_voxels, dtype=np.int64)
    first_point[point_voxel] = np.arange(keys.shape[0])
    return point_voxel, first_point


def _number_by_sort(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """As :func:`_number_by_table`, by sorting the keys (for a huge, sparse grid)."""
    order = np.argsort(keys)
    sorted_keys = keys[order]
    is_start = np.empty(sorted_keys.shape[0], dtype=bool)
    is_start[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=is_start[1:])
    starts = np.flatnonzero(is_start)
    point_voxel = np.empty(keys.shape[0], dtype=np.int64)
    point_voxel[order] = np.cumsum(is_start) - 1
    return point_voxel, order[starts]


def _voxel_mean(
    values: np.ndarray, point_voxel: np.ndarray, counts: np.ndarray, weights: np.ndarray | None
) -> np.ndarray:
    """(D, C) weighted mean of (N, C) values per voxel."""
    # Per-voxel sums by bincount over the voxel index: no gather of the points into key order.
    num_voxels = counts.shape[0]
    if weights is not None:
        values = values * weights[:, None]
    sums = np.stack(
        [np.bincount(point_voxel, values[:, i], num_voxels) for i in range(values.shape[1])],
        axis=1,
    )
    return sums / counts[:, None]


def voxel_downsample(
    xyz: np.ndarray,
    voxel_size: float,
    normals: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> VoxelGrid:
    """Mean of the points of each occupied voxel (no Python loop).

    Voxels are numbered in key order by an occupancy table when the grid's bounding box is
    small (O(N)), else by sorting the keys (a far outlier makes the box huge).

    The grid is anchored half a voxel below the cloud's minimum corner, so it moves with the
    cloud: shifting or scaling the input (and the voxel size) gives the same voxels.

    Args:
        xyz: (N, 3) points (m), N >= 1.
        voxel_size: voxel edge (m), > 0.
        normals: (N, 3) normals to average alongside, or None.
        weights: (N,) point weights (e.g. counts of an earlier, finer grid), or None (all 1).

    Returns:
        :class:`VoxelGrid`, voxels in increasing key order.

    Raises:
        InputError: the voxel is too small for the cloud's extent (keys would overflow).
    """
    keys, num_cells = _voxel_keys(xyz, voxel_size)
    if num_cells <= max(_DENSE_CELLS_PER_POINT * xyz.shape[0], 1 << 20):
        point_voxel, first_point = _number_by_table(keys, num_cells)
    else:
        point_voxel, first_point = _number_by_sort(keys)
    num_voxels = first_point.shape[0]
    counts = (
        np.bincount(point_voxel, minlength=num_voxels).astype(np.float64)
        if weights is None
        else np.bincount(point_voxel, weights, num_voxels)
    )
    return VoxelGrid(
        points=_voxel_mean(xyz, point_voxel, counts, weights),
        normals=None if normals is None else _voxel_mean(normals, point_voxel, counts, weights),
        counts=counts,
        point_voxel=point_voxel,
        first_point=first_point,
    )
