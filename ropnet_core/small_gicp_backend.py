"""The local map on small_gicp (optional): a Gaussian voxel map registered onto by VGICP.

The same role as :class:`ropnet_core.local_map.LocalMap` with :func:`~ropnet_core.local_map.
register_to_map`, in small_gicp's C++ (``pip install small_gicp``, the ``lidar`` extra): the map
is a ``small_gicp.GaussianVoxelMap`` (one Gaussian, mean and covariance, per voxel of edge
``voxel_size_m``, in the odometry frame) that a frame is added to in place, so no k-d tree over
the whole map is rebuilt per frame; a frame is registered onto it by voxelised GICP (each
point's Gaussian against that of the voxel it falls in). A frame is voxelised once (at half the
map voxel) and its per-point covariances (from ``num_neighbors`` neighbours) serve both its
registration and its insertion.

Memory bound: a voxel no frame has added to in the last ``lru_horizon`` insertions is dropped
(small_gicp's LRU, checked every ``lru_clear_cycle`` insertions), so the map holds at most
``(lru_horizon + lru_clear_cycle)`` times the voxels one frame touches, and a frame touches at
most its voxelised points. Each voxel costs about 200 bytes (mean, 4x4 covariance, count, hash
entry). Frame points beyond the tracker's radius never enter it.

Inliers and the information matrix are those of the point-to-plane view of the same map: a
source point is an inlier when its voxel is occupied and it lies within ``fitness_dist`` of that
voxel's plane (through the mean, normal to the covariance's smallest axis); the information is
the Huber-weighted ``J^T W J`` of those plane residuals, as the numpy backend's.

Threads: small_gicp's OpenMP runs ``num_threads`` threads (default 1: the work per frame is a
few milliseconds, and the cores belong to torch). It loads its own ``libgomp``, which reads
``OMP_WAIT_POLICY`` once, at import; :func:`load_small_gicp` sets it to ``PASSIVE`` (unless
set) before the first import, so idle OpenMP threads sleep instead of spinning against torch.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from importlib import import_module
from types import ModuleType
from typing import Any

import numpy as np

from ropnet_core.errors import InputError
from ropnet_core.icp_quality import _information
from ropnet_core.local_map import MapAlignment, origin_information, voxel_keys
from ropnet_core.refine import ICPResult
from ropnet_core.voxels import voxel_downsample

__all__ = [
    'GaussianMap',
    'GaussianMapConfig',
    'PreparedFrame',
    'load_small_gicp',
    'prepare_frame',
    'register_to_gaussian_map',
    'small_gicp_available',
]

_MIN_POINTS = 6


def load_small_gicp() -> ModuleType | None:
    """The ``small_gicp`` module, or None where it is not installed.

    Sets ``OMP_WAIT_POLICY=PASSIVE`` (unless already set) before the first import: the OpenMP
    runtime small_gicp brings reads it only then.
    """
    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
    try:
        return import_module('small_gicp')
    except ImportError:
        return None


def small_gicp_available() -> bool:
    """small_gicp can be imported."""
    return load_small_gicp() is not None


def _module() -> ModuleType:
    module = load_small_gicp()
    if module is None:
        raise InputError("the small_gicp backend needs small_gicp ('pip install small_gicp')")
    return module


@dataclass(frozen=True)
class GaussianMapConfig:
    """Shape of a :class:`GaussianMap`.

    Attributes:
        voxel_size_m: voxel edge (m), > 0; frames are voxelised at half of it.
        lru_horizon: a voxel not added to in this many insertions is dropped, >= 1.
        lru_clear_cycle: insertions between two such sweeps, >= 1.
        num_neighbors: neighbours of a frame point that give its covariance, >= 5.
        num_threads: small_gicp's OpenMP threads, >= 1.
    """

    voxel_size_m: float = 1.0
    lru_horizon: int = 100
    lru_clear_cycle: int = 10
    num_neighbors: int = 10
    num_threads: int = 1

    def __post_init__(self) -> None:
        if not (np.isfinite(self.voxel_size_m) and self.voxel_size_m > 0):
            raise InputError(f'voxel_size_m must be > 0, got {self.voxel_size_m}')
        if min(int(self.lru_horizon), int(self.lru_clear_cycle), int(self.num_threads)) < 1:
            raise InputError('lru_horizon, lru_clear_cycle and num_threads must be >= 1')
        if int(self.num_neighbors) < 5:
            raise InputError(f'num_neighbors must be >= 5, got {self.num_neighbors}')

    def max_voxels(self, points_per_frame: int) -> int:
        """The memory bound for frames of at most ``points_per_frame`` voxelised points."""
        return (int(self.lru_horizon) + int(self.lru_clear_cycle)) * int(points_per_frame)


@dataclass(frozen=True)
class PreparedFrame:
    """A frame voxelised for the Gaussian map (sensor frame).

    Attributes:
        points: (M, 3) float64 voxel centroids (m).
        point_voxel: (N,) int64 index into ``points`` of each input point.
        cloud: the same points as a ``small_gicp.PointCloud`` with their covariances.
    """

    points: np.ndarray
    point_voxel: np.ndarray
    cloud: Any


def prepare_frame(points: np.ndarray, config: GaussianMapConfig) -> PreparedFrame:
    """Voxelise ``points`` ((N, 3), finite, sensor frame) at half the map voxel and estimate the
    covariance of each voxel's centroid."""
    sg = _module()
    grid = voxel_downsample(np.asarray(points, dtype=np.float64), 0.5 * config.voxel_size_m)
    cloud = sg.PointCloud(grid.points)
    if grid.points.shape[0] >= _MIN_POINTS:
        tree = sg.KdTree(cloud, int(config.num_threads))
        sg.estimate_covariances(
            cloud,
            tree,
            min(int(config.num_neighbors), grid.points.shape[0]),
            int(config.num_threads),
        )
    return PreparedFrame(grid.points, np.asarray(grid.point_voxel, dtype=np.int64), cloud)


class GaussianMap:
    """small_gicp's Gaussian voxel map of recent frames (see the module docstring).

    Args:
        config: voxel size, LRU, covariance neighbourhood, threads.

    Raises:
        InputError: small_gicp is not installed.
    """

    def __init__(self, config: GaussianMapConfig | None = None) -> None:
        self.config = config or GaussianMapConfig()
        self._sg = _module()
        self._voxels: Any = None
        self._keys: np.ndarray | None = None
        self._means: np.ndarray | None = None
        self._normals: np.ndarray | None = None
        self._order: np.ndarray | None = None
        self._covs: np.ndarray | None = None
        self.num_updates = 0
        """Frames added since the map was created or cleared."""

    @property
    def voxels(self) -> Any:
        """The ``small_gicp.GaussianVoxelMap``; None while the map is empty."""
        return self._voxels

    @property
    def num_voxels(self) -> int:
        """Occupied voxels."""
        return 0 if self._voxels is None else int(self._voxels.size())

    @property
    def num_points(self) -> int:
        """Points registered onto: one Gaussian (its mean) per occupied voxel."""
        return self.num_voxels

    def clear(self) -> None:
        """Forget every voxel."""
        self._voxels = None
        self._keys = self._means = self._normals = self._order = self._covs = None
        self.num_updates = 0

    def update(self, frame: PreparedFrame, T_odom_sensor: np.ndarray) -> None:
        """Add a prepared frame at its pose ``T_odom_sensor`` ((4, 4))."""
        if frame.points.shape[0] < _MIN_POINTS:
            return
        if self._voxels is None:
            self._voxels = self._sg.GaussianVoxelMap(float(self.config.voxel_size_m))
            self._voxels.set_lru(int(self.config.lru_horizon), int(self.config.lru_clear_cycle))
        self._voxels.insert(frame.cloud, np.asarray(T_odom_sensor, dtype=np.float64))
        self._keys = self._means = self._normals = self._order = self._covs = None
        self.num_updates += 1

    def planes(self) -> tuple[np.ndarray, np.ndarray]:
        """``(keys (V,) sorted, means (V, 3))`` of the occupied voxels."""
        if self._keys is None:
            if self._voxels is None:
                return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
            means = np.asarray(self._voxels.voxel_points())[:, :3]
            keys = voxel_keys(means, self.config.voxel_size_m)
            order = np.argsort(keys)
            self._keys, self._means = keys[order], means[order]
            self._order = order
            self._normals = np.full(means.shape, np.nan)
        return self._keys, self._means

    def normals(self, idx: np.ndarray) -> np.ndarray:
        """(K, 3) unit normals of the voxels ``idx`` (into :meth:`planes`): the smallest axis
        of each one's covariance, worked out the first time it is asked for."""
        self.planes()
        missing = np.unique(idx[np.isnan(self._normals[idx, 0])])
        if missing.size:
            if self._covs is None:
                self._covs = np.asarray(self._voxels.voxel_covs()).reshape(-1, 4, 4)
            blocks = self._covs[self._order[missing], :3, :3]
            self._normals[missing] = np.linalg.eigh(blocks)[1][:, :, 0]
        return self._normals[idx]


def _voxel_of(keys: np.ndarray, query: np.ndarray) -> np.ndarray:
    """(Q,) index into the sorted ``keys`` of each query key, -1 where it is absent."""
    if keys.shape[0] == 0:
        return np.full(query.shape[0], -1, dtype=np.int64)
    at = np.minimum(np.searchsorted(keys, query), keys.shape[0] - 1)
    return np.where(keys[at] == query, at, -1)


def register_to_gaussian_map(
    frame: PreparedFrame,
    gaussian_map: GaussianMap,
    T_init: np.ndarray,
    *,
    fitness_dist: float,
    max_iters: int = 20,
    score_initial: bool = True,
) -> MapAlignment:
    """VGICP of a prepared frame onto the map from ``T_init`` (``T_odom_source`` (4, 4)).

    Args:
        score_initial: also score ``T_init`` (``icp.initial_fitness`` / ``initial_rmse``);
            False leaves them NaN and saves a pass over the frame (about a tenth of a sweep's
            time), for callers that judge the result alone.

    Returns:
        :class:`~ropnet_core.local_map.MapAlignment` over ``frame.points``: ``icp.fitness`` is
        the fraction of them within ``fitness_dist`` of their voxel's plane, ``inlier_rmse``
        the RMS of those plane distances (m).

    Raises:
        InputError: the map is empty.
    """
    voxels = gaussian_map.voxels
    if voxels is None:
        raise InputError('the local map is empty')
    cfg = gaussian_map.config
    T_init = np.asarray(T_init, dtype=np.float64)
    result = gaussian_map._sg.align(
        voxels,
        frame.cloud,
        T_init,
        max_correspondence_distance=float(cfg.voxel_size_m),
        num_threads=int(cfg.num_threads),
        max_iterations=int(max_iters),
    )
    T = np.asarray(result.T_target_source, dtype=np.float64)
    moved, inlier, idx, residual = _plane_inliers(frame.points, T, gaussian_map, fitness_dist)
    initial_fitness, initial_rmse = (
        _score(frame.points, T_init, gaussian_map, fitness_dist)
        if score_initial
        else (math.nan, math.nan)
    )
    _, means = gaussian_map.planes()
    delta = fitness_dist / 3.0  # the numpy backend's Huber threshold
    matched = idx[inlier]
    p, q, n = moved[inlier], means[matched], gaussian_map.normals(matched)
    icp = ICPResult(
        T_target_source=T,
        fitness=float(inlier.mean()) if inlier.size else 0.0,
        inlier_rmse=_rms(residual[inlier]),
        initial_fitness=initial_fitness,
        initial_rmse=initial_rmse,
        num_iters=int(result.iterations),
        converged=bool(result.converged),
        information=_information(p, q, n, delta),
    )
    information = origin_information(p, q, n, np.arange(matched.shape[0]), fitness_dist)
    return MapAlignment(icp, inlier, information)


def _score(
    points: np.ndarray, T: np.ndarray, gaussian_map: GaussianMap, fitness_dist: float
) -> tuple[float, float]:
    """``(fitness, inlier RMSE)`` of ``points`` moved by ``T`` on the map's planes."""
    _, inlier, _, residual = _plane_inliers(points, T, gaussian_map, fitness_dist)
    return (float(inlier.mean()) if inlier.size else 0.0), _rms(residual[inlier])


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2))) if values.size else float('inf')


def _plane_inliers(
    points: np.ndarray, T: np.ndarray, gaussian_map: GaussianMap, fitness_dist: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(moved (S, 3), inlier (S,), voxel index (S,), plane distance (S,))`` of ``points``
    moved by ``T``: an inlier's voxel is occupied and its plane within ``fitness_dist``."""
    keys, means = gaussian_map.planes()
    moved = points @ T[:3, :3].T + T[:3, 3]
    idx = _voxel_of(keys, voxel_keys(moved, gaussian_map.config.voxel_size_m))
    if keys.shape[0] == 0:
        none = np.zeros(points.shape[0], dtype=bool)
        return moved, none, idx, np.full(points.shape[0], np.inf)
    found = np.flatnonzero(idx >= 0)
    residual = np.full(points.shape[0], np.inf)
    offset = moved[found] - means[idx[found]]
    residual[found] = np.abs(np.einsum('ij,ij->i', offset, gaussian_map.normals(idx[found])))
    return moved, residual <= fitness_dist, idx, residual
