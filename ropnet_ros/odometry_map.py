"""ROS-free scan-to-map registration of the frame tracker (``tracking.target: local_map``).

With ``TrackerConfig.target == 'local_map'`` the tracker keeps a :class:`ropnet_core.local_map.
LocalMap` of the recent frames' points in the odometry frame and registers each frame onto it by
point-to-plane ICP from the motion prediction, KISS-ICP's way; the registrar (the network and
its refinement, frame to frame) takes over where the prediction is poor:

    * start-up and after a reset (no motion known yet: the map holds one frame),
    * after a drop-out (the frame before was predicted, or the gap since the last frame tracked
      is over :data:`DROP_OUT_FRAMES` frame periods),
    * a jerk: the map registration explains less of the frame than ``local_map.min_fitness``.

Where the prediction is poor the registrar goes first and the map is the fallback; otherwise
the map goes first and the registrar is the fallback. Valid frames (and the first frame, a
reset, a re-initialisation) go into the map at their pose; predicted frames do not. A frame
with per-point times that could not be deskewed (start-up, reset) enters the map only while
the map is empty, and the first deskewed frame after it replaces that content; the frame the
registrar registers next enters deskewed with the motion it found, so that the map registers
from the frame after it.

A map registration is reported as a :class:`MapRegistration`: ``T_target_source`` relative to
the reference frame like the registrar's, and ``overlap_score`` each input point's inlier
status (1: its voxel of the registered cloud lies within the inlier distance of the map after
the registration, 0: not, or the point was cropped by range), so the published overlap cloud
shows what the map explains. Frames the registrar registered keep the network's overlap scores.

Backends (``backend``): ``'numpy'`` is :class:`ropnet_core.local_map.LocalMap` (points with
normals, a k-d tree rebuilt per frame, our point-to-plane ICP); ``'small_gicp'`` is
:class:`ropnet_core.small_gicp_backend.GaussianMap` (Gaussian voxels updated in place, VGICP in
C++; the optional small_gicp package); ``'auto'`` takes small_gicp where it can be imported,
else numpy. On the simulated rolling-shutter street the small_gicp backend takes less time per
sweep with a lower ATE (``docs/benchmarks.md``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ropnet_core.errors import InputError
from ropnet_core.local_map import LocalMap, LocalMapConfig, MapAlignment, register_to_map
from ropnet_core.small_gicp_backend import (
    GaussianMap,
    GaussianMapConfig,
    PreparedFrame,
    prepare_frame,
    register_to_gaussian_map,
    small_gicp_available,
)
from ropnet_core.voxels import voxel_downsample
from ropnet_ros.odometry_motion import adjoint
from ropnet_ros.odometry_types import MAP_BACKENDS, MapTrackingConfig

__all__ = [
    'BACKENDS',
    'DROP_OUT_FRAMES',
    'MapBackend',
    'MapRegistration',
    'MapTracking',
    'nearest_rigid',
    'resolve_backend',
]

DROP_OUT_FRAMES = 2.5
"""A gap since the last frame tracked longer than this many times the last motion's duration
is a drop-out: the registrar registers the frame."""
INSERT_VOXEL_FRACTION = 0.5
"""Frames enter the map voxelised at this fraction of its voxel (KISS-ICP's)."""
SOURCE_VOXEL_FRACTION = 1.5
"""Frames are registered onto the map voxelised at this multiple of its voxel (KISS-ICP's)."""
INLIER_VOXEL_FRACTION = 0.5
"""The map ICP's final gate and inlier distance, as a fraction of the voxel."""
MIN_SOURCE_POINTS = 6

MapBackend = Literal['auto', 'numpy', 'small_gicp']
BACKENDS: tuple[str, ...] = MAP_BACKENDS


def resolve_backend(backend: str) -> str:
    """``'numpy'`` or ``'small_gicp'`` for a requested backend (``'auto'``: small_gicp where
    it can be imported).

    Raises:
        InputError: an unknown backend, or ``'small_gicp'`` without small_gicp installed.
    """
    if backend not in BACKENDS:
        raise InputError(f'local map backend must be one of {BACKENDS}, got {backend!r}')
    if backend == 'auto':
        return 'small_gicp' if small_gicp_available() else 'numpy'
    if backend == 'small_gicp' and not small_gicp_available():
        raise InputError(
            "local map backend 'small_gicp' needs small_gicp ('pip install small_gicp')"
        )
    return backend


def nearest_rigid(T: np.ndarray) -> np.ndarray:
    """(4, 4) ``T`` with its rotation block replaced by the nearest rotation (SVD): a start
    that is not quite rigid (rounding, a registrar's tolerance) would stay so through ICP."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    if np.linalg.det(U @ Vt) < 0.0:
        U[:, -1] *= -1.0
    T[:3, :3] = U @ Vt
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


@dataclass(frozen=True)
class MapRegistration:
    """A frame registered onto the local map (the fields of ``RegistrationLike``).

    Attributes:
        T_target_source: (4, 4) float64 ``T_reference_current``.
        valid: the fitness reached ``local_map.min_fitness``.
        reason: why not ('' when valid).
        fitness: fraction of the registered (voxelised) frame within the inlier distance.
        inlier_rmse: RMS distance of those inliers (m).
        overlap_score: (N_input,) float32, 1 at the points whose voxel is an inlier, else 0.
        representative_idx: (0,) int64 (no network ran).
        timings_s: ``{'map_icp', 'total'}`` (s).
        information: (6, 6) ``J^T W J`` of the left twist ``[v, w]`` at the reference frame's
            origin.
        condition_ratio: smallest / largest eigenvalue of the information (as the registrar's).
        start: ``'prediction'``.
        T_odom_current: (4, 4) the registered pose in the odometry frame.
    """

    T_target_source: np.ndarray
    valid: bool
    reason: str
    fitness: float
    inlier_rmse: float
    overlap_score: np.ndarray
    representative_idx: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    timings_s: dict[str, float] = field(default_factory=dict)
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    condition_ratio: float = 0.0
    start: str = 'prediction'
    T_odom_current: np.ndarray = field(default_factory=lambda: np.eye(4))


class MapTracking:
    """The local map of a tracker and the registration onto it (see the module docstring).

    Args:
        config: the ``local_map`` section of the tracker's config (``backend``: ``'auto'``,
            ``'numpy'`` or ``'small_gicp'``, the module docstring; ``num_threads``: small_gicp's
            OpenMP threads).

    Raises:
        InputError: an unknown backend, or small_gicp asked for and not installed.
    """

    def __init__(self, config: MapTrackingConfig) -> None:
        self.config = config
        self.backend = resolve_backend(config.backend)
        """The backend in use: ``'numpy'`` or ``'small_gicp'``."""
        self.map: LocalMap | GaussianMap
        if self.backend == 'small_gicp':
            self.map = GaussianMap(
                GaussianMapConfig(voxel_size_m=config.voxel_size_m, num_threads=config.num_threads)
            )
        else:
            self.map = LocalMap(
                LocalMapConfig(
                    voxel_size_m=config.voxel_size_m,
                    max_points_per_voxel=config.max_points_per_voxel,
                    radius_m=config.radius_m,
                )
            )
        self._skewed = False
        """The map holds only frames that had per-point times but were not deskewed."""
        self._prepared: tuple[np.ndarray, PreparedFrame] | None = None
        """The last frame registered (the array given) and its preparation (small_gicp): the
        same frame is then inserted without preparing it again."""

    @property
    def ready(self) -> bool:
        """The map holds points to register onto (small_gicp: and not only a sweep that could
        not be deskewed, which VGICP slides along a street from; the registrar takes those)."""
        if isinstance(self.map, GaussianMap):
            return self.map.voxels is not None and not self._skewed
        return self.map.tree is not None

    def clear(self) -> None:
        """Forget the map (a reset, a re-initialisation)."""
        self.map.clear()
        self._skewed = False
        self._prepared = None

    def _prepare(self, points: np.ndarray, usable: np.ndarray) -> PreparedFrame:
        """The frame's in-range points prepared for the Gaussian map (reused for the array
        registered last)."""
        if self._prepared is not None and self._prepared[0] is points:
            return self._prepared[1]
        xyz = np.asarray(points[usable, :3], dtype=np.float64)
        frame = prepare_frame(xyz, self.map.config)
        self._prepared = (points, frame)
        return frame

    def _in_range(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: finite xyz rows within [min_range_m, radius_m] of the sensor."""
        xyz = np.asarray(points, dtype=np.float64)[:, :3]
        squared = np.einsum('ij,ij->i', xyz, xyz)
        with np.errstate(invalid='ignore'):
            return (squared >= self.config.min_range_m**2) & (squared <= self.config.radius_m**2)

    def insert(self, points: np.ndarray, T_odom_sensor: np.ndarray, skewed: bool) -> None:
        """Add a frame at its pose.

        Args:
            points: (N, 3) or (N, 6) the frame in the sensor frame (m).
            T_odom_sensor: (4, 4) its pose.
            skewed: the frame had per-point times but was not deskewed: it enters an empty map
                only, and is replaced by the first frame that was deskewed.
        """
        empty = self.map.num_points == 0
        if skewed and not empty:
            return
        if not skewed and self._skewed:
            self.map.clear()
        self._skewed = skewed
        T = np.asarray(T_odom_sensor, dtype=np.float64)
        if isinstance(self.map, GaussianMap):
            usable = self._in_range(points)
            if usable.any():
                self.map.update(self._prepare(points, usable), T)
            return
        xyz = np.asarray(points, dtype=np.float64)[:, :3]
        xyz = xyz[self._in_range(xyz)]
        if xyz.shape[0] == 0:
            return
        cloud = voxel_downsample(xyz, INSERT_VOXEL_FRACTION * self.config.voxel_size_m).points
        self.map.update(cloud @ T[:3, :3].T + T[:3, 3], T[:3, 3])

    def register(
        self, points: np.ndarray, T_odom_predicted: np.ndarray, T_odom_reference: np.ndarray
    ) -> MapRegistration:
        """Register a frame onto the map from the predicted pose.

        Args:
            points: (N, 3) or (N, 6) the frame in the sensor frame (m).
            T_odom_predicted: (4, 4) the motion prediction of its pose.
            T_odom_reference: (4, 4) the reference frame's pose (the result is relative to it).

        Returns:
            :class:`MapRegistration`; invalid when too few points are in range or the fitness
            is below ``local_map.min_fitness``.
        """
        start = time.perf_counter()
        cfg = self.config
        points = np.asarray(points)
        usable = self._in_range(points)
        overlap = np.zeros(points.shape[0], dtype=np.float32)
        # The exact inverse: the pose the tracker chains back, T_odom_reference @ T_target_source,
        # is then the map's pose, rigid even when the reference's rotation is not quite so.
        T_reference_inverse = np.linalg.inv(np.asarray(T_odom_reference, dtype=np.float64))
        T_odom_predicted = nearest_rigid(T_odom_predicted)
        if int(usable.sum()) < MIN_SOURCE_POINTS:
            return MapRegistration(
                T_reference_inverse @ T_odom_predicted,
                False,
                f'local map: {int(usable.sum())} points in range',
                0.0,
                float('inf'),
                overlap,
            )
        if isinstance(self.map, GaussianMap):
            frame = self._prepare(points, usable)
            alignment = register_to_gaussian_map(
                frame,
                self.map,
                T_odom_predicted,
                fitness_dist=INLIER_VOXEL_FRACTION * cfg.voxel_size_m,
                max_iters=cfg.max_iters,
                # The map judges the result alone (min_fitness): the start needs no score.
                score_initial=False,
            )
            overlap[usable] = alignment.inlier[frame.point_voxel]
            return self._result(alignment, overlap, T_odom_reference, time.perf_counter() - start)
        grid = voxel_downsample(
            np.asarray(points[usable, :3], dtype=np.float64),
            SOURCE_VOXEL_FRACTION * cfg.voxel_size_m,
        )
        alignment = self._align(grid.points, T_odom_predicted)
        overlap[usable] = alignment.inlier[grid.point_voxel]
        return self._result(alignment, overlap, T_odom_reference, time.perf_counter() - start)

    def _align(self, points: np.ndarray, T_odom_predicted: np.ndarray) -> MapAlignment:
        """Point-to-plane ICP of ``points`` ((M, 3) voxelised, sensor frame) onto the map."""
        cfg = self.config
        gate = INLIER_VOXEL_FRACTION * cfg.voxel_size_m
        return register_to_map(
            points,
            self.map,
            T_odom_predicted,
            max_corr_dist=max(cfg.max_correspondence_m, gate),
            fitness_dist=gate,
            max_iters=cfg.max_iters,
        )

    def _result(
        self,
        alignment: MapAlignment,
        overlap: np.ndarray,
        T_odom_reference: np.ndarray,
        seconds: float,
    ) -> MapRegistration:
        """The alignment as a :class:`MapRegistration` relative to the reference frame."""
        cfg = self.config
        icp = alignment.icp
        T_odom_reference = np.asarray(T_odom_reference, dtype=np.float64)
        # Information at the odometry origin -> at the reference frame's origin: a left twist
        # xi_ref of T_reference_current is Ad(T_odom_reference) xi_ref at the odometry origin.
        A = adjoint(T_odom_reference)
        information = A.T @ alignment.information @ A
        valid = icp.fitness >= cfg.min_fitness
        return MapRegistration(
            T_target_source=np.linalg.inv(T_odom_reference) @ icp.T_target_source,
            valid=bool(valid),
            reason='' if valid else f'local map fitness {icp.fitness:.3f} < {cfg.min_fitness}',
            fitness=float(icp.fitness),
            inlier_rmse=float(icp.inlier_rmse),
            overlap_score=overlap,
            timings_s={'map_icp': seconds, 'total': seconds},
            information=0.5 * (information + information.T),
            condition_ratio=icp.condition_ratio,
            T_odom_current=icp.T_target_source.copy(),
        )
