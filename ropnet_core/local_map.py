"""A local map for scan-to-map odometry: voxel-hashed recent points around the sensor (numpy).

The map holds deskewed points in the odometry frame, hashed by the integer voxel they fall in
(edge ``voxel_size_m``). Like KISS-ICP's voxel hash map it keeps at most
``max_points_per_voxel`` points per voxel (the first ones to arrive: a voxel that is full takes
no more, so a static scene stops growing where the sensor dwells) and forgets points farther
than ``radius_m`` from the sensor's latest position. Each point carries a unit normal, estimated
when it is added from its neighbours in the map (the points of earlier frames included), so the
map is a point-to-plane target without a normal pass over all of it per frame; a normal's sign
is arbitrary (the point-to-plane residual does not depend on it).

Memory bound: ``points <= max_points_per_voxel * occupied voxels``, and the occupied voxels lie
within ``radius_m`` of the sensor, so ``points <= max_points_per_voxel * (2 * radius_m /
voxel_size_m + 1) ** 3`` (a LiDAR sees surfaces, so in practice far fewer voxels are occupied).
Each point costs 56 bytes (position, normal, key) plus its share of the k-d tree (about as
much again).

Storage is a flat array sorted by voxel key: adding a frame is a few sorts of the new points,
a binary search into the map and one merge, with no Python loop over points or voxels.

:func:`register_to_map` aligns a cloud to the map by point-to-plane ICP
(:func:`ropnet_core.refine.point_to_plane_icp`) and returns, besides ICP's result, the inlier
status of each source point and the information matrix of the left twist ``[v, w]`` at the map
origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ropnet_core.errors import InputError
from ropnet_core.preprocess import estimate_normals, query_workers
from ropnet_core.refine import ICPResult, point_to_plane_icp

__all__ = [
    'LocalMap',
    'LocalMapConfig',
    'MapAlignment',
    'origin_information',
    'register_to_map',
    'voxel_keys',
]

_KEY_BITS = 21
"""Bits per voxel coordinate in a key: voxel indices in [-2^20, 2^20)."""
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
_MIN_NORMAL_NEIGHBOURS = 3


@dataclass(frozen=True)
class LocalMapConfig:
    """Shape of a :class:`LocalMap`.

    Attributes:
        voxel_size_m: voxel edge (m), > 0.
        max_points_per_voxel: most points a voxel keeps, >= 1.
        radius_m: points farther than this from the sensor's latest position are dropped (m).
        normal_neighbors: map points (the point included) whose spread gives a new point's
            normal, >= 3.
    """

    voxel_size_m: float = 1.0
    max_points_per_voxel: int = 20
    radius_m: float = 100.0
    normal_neighbors: int = 10

    def __post_init__(self) -> None:
        if not (np.isfinite(self.voxel_size_m) and self.voxel_size_m > 0):
            raise InputError(f'voxel_size_m must be > 0, got {self.voxel_size_m}')
        if int(self.max_points_per_voxel) < 1:
            raise InputError(f'max_points_per_voxel must be >= 1, got {self.max_points_per_voxel}')
        if not (np.isfinite(self.radius_m) and self.radius_m > 0):
            raise InputError(f'radius_m must be > 0, got {self.radius_m}')
        if int(self.normal_neighbors) < _MIN_NORMAL_NEIGHBOURS:
            raise InputError(f'normal_neighbors must be >= 3, got {self.normal_neighbors}')

    @property
    def max_points(self) -> int:
        """The memory bound: most points the map can hold within its radius."""
        cells = int(np.ceil(2.0 * self.radius_m / self.voxel_size_m)) + 1
        return int(self.max_points_per_voxel) * cells**3


def voxel_keys(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """(N,) int64 key of each point's voxel ``floor(p / voxel_size_m)``, packed 21 bits a axis.

    Raises:
        InputError: a point lies outside the +-2^20 voxels a key can address.
    """
    cells = np.floor(points * (1.0 / voxel_size_m))
    if cells.size and (cells.min() < -_KEY_OFFSET or cells.max() >= _KEY_OFFSET):
        raise InputError(
            f'points beyond {_KEY_OFFSET * voxel_size_m:g} m of the origin cannot be hashed at '
            f'voxel size {voxel_size_m:g} m'
        )
    cells = cells.astype(np.int64) + _KEY_OFFSET
    return (cells[:, 0] << (2 * _KEY_BITS)) | (cells[:, 1] << _KEY_BITS) | cells[:, 2]


def _rank_in_group(sorted_keys: np.ndarray) -> np.ndarray:
    """(N,) position of each element among the equal keys before it (keys sorted)."""
    if sorted_keys.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    group = np.cumsum(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]) - 1
    return np.arange(sorted_keys.shape[0]) - starts[group]


class LocalMap:
    """Voxel-hashed points of recent frames in the odometry frame (see the module docstring).

    Args:
        config: voxel size, per-voxel cap, radius, normal neighbourhood.
    """

    def __init__(self, config: LocalMapConfig | None = None) -> None:
        self.config = config or LocalMapConfig()
        self._points = np.zeros((0, 3))
        self._normals = np.zeros((0, 3))
        self._keys = np.zeros(0, dtype=np.int64)
        self._tree: cKDTree | None = None
        self.num_updates = 0
        """Frames added since the map was created or cleared."""

    @property
    def points(self) -> np.ndarray:
        """(M, 3) float64 map points in the odometry frame (m), sorted by voxel (read-only)."""
        view = self._points.view()
        view.flags.writeable = False
        return view

    @property
    def normals(self) -> np.ndarray:
        """(M, 3) float64 unit normals of :attr:`points` (read-only)."""
        view = self._normals.view()
        view.flags.writeable = False
        return view

    @property
    def tree(self) -> cKDTree | None:
        """k-d tree over :attr:`points`; None while the map is empty."""
        return self._tree

    @property
    def num_points(self) -> int:
        """M, the points held."""
        return int(self._points.shape[0])

    @property
    def num_voxels(self) -> int:
        """Occupied voxels."""
        keys = self._keys
        return int(keys.shape[0] and 1 + np.count_nonzero(keys[1:] != keys[:-1]))

    def points_per_voxel(self) -> np.ndarray:
        """(V,) int64 points of each occupied voxel."""
        return np.unique(self._keys, return_counts=True)[1]

    def clear(self) -> None:
        """Forget every point."""
        self._points = np.zeros((0, 3))
        self._normals = np.zeros((0, 3))
        self._keys = np.zeros(0, dtype=np.int64)
        self._tree = None
        self.num_updates = 0

    def update(self, points_odom: np.ndarray, sensor_position: np.ndarray) -> int:
        """Add a frame's points, then drop those beyond the radius of the sensor.

        Args:
            points_odom: (N, 3) points in the odometry frame (m); non-finite rows are ignored.
                Each voxel takes them (in order) while it has fewer than the cap.
            sensor_position: (3,) the sensor's position in the odometry frame (m).

        Returns:
            How many of the points were kept.

        Raises:
            InputError: bad shapes, or points too far from the origin to hash.
        """
        points_odom = np.asarray(points_odom, dtype=np.float64)
        origin = np.asarray(sensor_position, dtype=np.float64).reshape(-1)
        if points_odom.ndim != 2 or points_odom.shape[1] != 3 or origin.shape != (3,):
            raise InputError(
                f'points_odom must be (N, 3) and sensor_position (3,), got '
                f'{points_odom.shape} and {origin.shape}'
            )
        radius = float(self.config.radius_m)
        near = np.einsum('ij,ij->i', points_odom - origin, points_odom - origin) <= radius**2
        new = points_odom[near & np.isfinite(points_odom).all(axis=1)]
        added = self._insert(new)
        added = added[self._prune(origin)]
        # Unbalanced, uncompacted: half the build time of scipy's default on a map of street
        # sweeps (the queries are exact either way), and the tree is rebuilt every frame.
        self._tree = (
            cKDTree(self._points, balanced_tree=False, compact_nodes=False)
            if self.num_points
            else None
        )
        self._estimate_new_normals(added)
        self.num_updates += 1
        return int(added.sum())

    def _insert(self, new: np.ndarray) -> np.ndarray:
        """Merge the points each voxel still has room for; (M,) True at the points added."""
        keys = voxel_keys(new, self.config.voxel_size_m)
        order = np.argsort(keys, kind='stable')
        new, keys = new[order], keys[order]
        held = np.searchsorted(self._keys, keys, 'right') - np.searchsorted(self._keys, keys)
        keep = held + _rank_in_group(keys) < int(self.config.max_points_per_voxel)
        new, keys = new[keep], keys[keep]
        at = np.searchsorted(self._keys, keys, 'right')
        self._keys = np.insert(self._keys, at, keys)
        self._points = np.insert(self._points, at, new, axis=0)
        self._normals = np.insert(self._normals, at, np.zeros_like(new), axis=0)
        added = np.zeros(self._keys.shape[0], dtype=bool)
        added[at + np.arange(at.shape[0])] = True
        return added

    def _prune(self, origin: np.ndarray) -> np.ndarray:
        """Drop the points beyond the radius of ``origin`` (keeps the key order); (M,) True at
        the points kept."""
        offset = self._points - origin
        near = np.einsum('ij,ij->i', offset, offset) <= float(self.config.radius_m) ** 2
        if not near.all():
            self._points, self._normals = self._points[near], self._normals[near]
            self._keys = self._keys[near]
        return near

    def _estimate_new_normals(self, added: np.ndarray) -> None:
        """Normals of the points just added, from their neighbours in the whole map."""
        if self._tree is None:
            return
        subset = np.flatnonzero(added)
        if subset.shape[0] == 0 or self.num_points < _MIN_NORMAL_NEIGHBOURS:
            return
        k = min(int(self.config.normal_neighbors), self.num_points)
        self._normals[subset] = estimate_normals(self._points, self._tree, k, subset=subset)


@dataclass(frozen=True)
class MapAlignment:
    """Result of :func:`register_to_map`.

    Attributes:
        icp: ICP's result; ``icp.T_target_source`` is ``T_odom_source``.
        inlier: (S,) bool, each source point within ``fitness_dist`` of a map point at the result.
        information: (6, 6) float64 ``J^T W J`` of the left twist ``[v (m), w (rad)]`` at the
            map origin over the correspondences within the final gate (Huber weights); zeros
            under six.
    """

    icp: ICPResult
    inlier: np.ndarray
    information: np.ndarray


def register_to_map(
    source: np.ndarray,
    local_map: LocalMap,
    T_init: np.ndarray,
    *,
    max_corr_dist: float,
    fitness_dist: float,
    max_iters: int = 20,
) -> MapAlignment:
    """Point-to-plane ICP of ``source`` onto the map from ``T_init``.

    Args:
        source: (S, 3) points in the sensor frame (m).
        local_map: a non-empty map.
        T_init: (4, 4) start of ``T_odom_source``, e.g. the motion prediction.
        max_corr_dist: gate of the first ICP stage (m).
        fitness_dist: inlier distance (m); also the final gate.
        max_iters: most Gauss-Newton steps.

    Returns:
        :class:`MapAlignment`.

    Raises:
        InputError: the map is empty, or bad shapes.
    """
    tree = local_map.tree
    if tree is None:
        raise InputError('the local map is empty')
    target, normals = local_map.points, local_map.normals
    icp = point_to_plane_icp(
        source,
        target,
        normals,
        T_init,
        max_corr_dist=max_corr_dist,
        fitness_dist=fitness_dist,
        final_corr_dist=fitness_dist,
        max_iters=max_iters,
        target_tree=tree,
    )
    T = icp.T_target_source
    moved = np.asarray(source, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    dist, idx = tree.query(
        moved, k=1, distance_upper_bound=fitness_dist, workers=query_workers(moved.shape[0])
    )
    inlier = dist <= fitness_dist
    information = origin_information(moved[inlier], target, normals, idx[inlier], fitness_dist)
    return MapAlignment(icp, inlier, information)


def origin_information(
    p: np.ndarray, target: np.ndarray, normals: np.ndarray, idx: np.ndarray, gate: float
) -> np.ndarray:
    """(6, 6) Huber-weighted ``J^T W J``, ``J = [n, p x n]``, of the plane residuals of ``p``
    ((K, 3), moved source points) against ``target[idx]`` with ``normals[idx]``: the
    information of the left twist ``[v, w]`` at the origin; zeros under six points."""
    if p.shape[0] < 6:
        return np.zeros((6, 6))
    q, n = target[idx], normals[idx]
    residual = np.abs(np.einsum('ij,ij->i', p - q, n))
    delta = gate / 3.0  # ICP's Huber threshold
    weight = np.where(residual <= delta, 1.0, delta / np.maximum(residual, 1e-300))
    J = np.concatenate([n, np.cross(p, n)], axis=1)
    information = (J * weight[:, None]).T @ J
    return 0.5 * (information + information.T)
