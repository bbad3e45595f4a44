"""Range sensors and scanning (ROS-free): a depth camera and a spinning LiDAR, their ray
directions and range noise, a global-shutter :func:`scan` and a rolling-shutter
:func:`scan_sweep`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ropnet_core.errors import InputError
from ropnet_ros.ray_casting import cast_rays
from ropnet_ros.scene_primitives import Scene

__all__ = ['DepthCamera', 'Sensor', 'SpinningLidar', 'scan', 'scan_sweep']


@dataclass(frozen=True)
class DepthCamera:
    """A pinhole depth camera; its frame is the optical one (x right, y down, z forward).

    The noise follows the usual structured-light model: the standard deviation of the range grows
    with the square of the distance.

    Attributes:
        width: image columns (pixels).
        height: image rows (pixels).
        fov_x_deg: horizontal field of view (deg); square pixels.
        min_range_m: nearest valid return along a ray (m).
        max_range_m: farthest valid return along a ray (m).
        noise_base_m: range noise standard deviation at zero range (m).
        noise_quadratic_per_m: added standard deviation per squared metre of range (1/m).
        dropout: probability that a valid return is lost.
    """

    width: int = 160
    height: int = 120
    fov_x_deg: float = 58.0
    min_range_m: float = 0.2
    max_range_m: float = 3.0
    noise_base_m: float = 0.001
    noise_quadratic_per_m: float = 0.0015
    dropout: float = 0.0

    def ray_directions(self) -> np.ndarray:
        """(height * width, 3) unit ray directions in the sensor frame, row-major pixels."""
        if self.width < 1 or self.height < 1 or not 0 < self.fov_x_deg < 180:
            raise InputError(f'DepthCamera: bad resolution or field of view: {self}')
        focal = 0.5 * self.width / math.tan(math.radians(0.5 * self.fov_x_deg))
        cols = (np.arange(self.width) + 0.5 - 0.5 * self.width) / focal
        rows = (np.arange(self.height) + 0.5 - 0.5 * self.height) / focal
        grid_x, grid_y = np.meshgrid(cols, rows)
        rays = np.stack([grid_x.ravel(), grid_y.ravel(), np.ones(grid_x.size)], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def range_noise_sigma(self, ranges_m: np.ndarray) -> np.ndarray:
        """(R,) standard deviation of the range noise (m) at ``ranges_m`` (R,)."""
        return self.noise_base_m + self.noise_quadratic_per_m * ranges_m**2


@dataclass(frozen=True)
class SpinningLidar:
    """A spinning multi-beam LiDAR; its frame is x forward, y left, z up.

    Attributes:
        num_beams: beams, evenly spread over ``[min_elevation_deg, max_elevation_deg]``.
        num_azimuths: firings per revolution, evenly spread over 360 deg.
        min_elevation_deg: lowest beam (deg, negative below the horizon).
        max_elevation_deg: highest beam (deg).
        min_range_m: nearest valid return (m).
        max_range_m: farthest valid return (m).
        noise_sigma_m: range noise standard deviation (m).
        dropout: probability that a valid return is lost.
    """

    num_beams: int = 16
    num_azimuths: int = 900
    min_elevation_deg: float = -15.0
    max_elevation_deg: float = 15.0
    min_range_m: float = 0.5
    max_range_m: float = 40.0
    noise_sigma_m: float = 0.02
    dropout: float = 0.02

    def ray_directions(self) -> np.ndarray:
        """(num_beams * num_azimuths, 3) unit ray directions in the sensor frame, beam-major."""
        if self.num_beams < 1 or self.num_azimuths < 1:
            raise InputError(f'SpinningLidar: bad resolution: {self}')
        elevations = np.radians(
            np.linspace(self.min_elevation_deg, self.max_elevation_deg, self.num_beams)
        )
        azimuths = np.linspace(0.0, 2 * math.pi, self.num_azimuths, endpoint=False)
        elev, azim = np.meshgrid(elevations, azimuths, indexing='ij')
        return np.stack(
            [np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], axis=-1
        ).reshape(-1, 3)

    def range_noise_sigma(self, ranges_m: np.ndarray) -> np.ndarray:
        """(R,) standard deviation of the range noise (m): constant ``noise_sigma_m``."""
        return np.full_like(ranges_m, self.noise_sigma_m)


Sensor = DepthCamera | SpinningLidar


def scan(
    scene: Scene,
    sensor: Sensor,
    T_world_sensor: np.ndarray,
    rng: np.random.Generator,
    noise: bool = True,
) -> np.ndarray:
    """Simulate one scan.

    Rays are cast from the sensor origin, the nearest hit kept (occlusion), ranges outside
    ``[min_range_m, max_range_m]`` dropped, Gaussian range noise added and the points expressed in
    the sensor frame.

    Args:
        scene: the world.
        sensor: ray pattern, range window and noise model.
        T_world_sensor: (4,4) pose of the sensor in the world (maps sensor points into the world).
        rng: source of the noise and dropout.
        noise: add range noise and dropout; ``False`` returns exact surface points.

    Returns:
        (N,3) float32 points in the sensor frame (m), N <= number of rays, all finite.
    """
    return _scan_rays(scene, sensor, sensor.ray_directions(), T_world_sensor, rng, noise)


def _scan_rays(
    scene: Scene,
    sensor: Sensor,
    rays_sensor: np.ndarray,
    T_world_sensor: np.ndarray,
    rng: np.random.Generator,
    noise: bool,
) -> np.ndarray:
    """:func:`scan` of the given (R, 3) unit rays in the sensor frame."""
    T_world_sensor = np.asarray(T_world_sensor, dtype=np.float64)
    if T_world_sensor.shape != (4, 4) or not np.all(np.isfinite(T_world_sensor)):
        raise InputError('scan: T_world_sensor must be a finite (4, 4) array')
    rotation, origin = T_world_sensor[:3, :3], T_world_sensor[:3, 3]
    ranges = cast_rays(scene, origin, rays_sensor @ rotation.T, sensor.max_range_m)
    valid = np.isfinite(ranges) & (ranges >= sensor.min_range_m) & (ranges <= sensor.max_range_m)
    rays_sensor, ranges = rays_sensor[valid], ranges[valid]
    if noise:
        ranges = ranges + rng.standard_normal(len(ranges)) * sensor.range_noise_sigma(ranges)
        kept = (
            (rng.random(len(ranges)) >= sensor.dropout)
            & (ranges >= sensor.min_range_m)
            & (ranges <= sensor.max_range_m)
        )
        rays_sensor, ranges = rays_sensor[kept], ranges[kept]
    return (rays_sensor * ranges[:, None]).astype(np.float32)


def scan_sweep(
    scene: Scene,
    sensor: SpinningLidar,
    pose_at: Callable[[float], np.ndarray],
    start_s: float,
    sweep_s: float,
    rng: np.random.Generator,
    noise: bool = True,
    slices: int = 100,
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate one rolling-shutter sweep of a spinning LiDAR.

    The azimuth columns are fired in order over ``sweep_s``, in ``slices`` groups of
    consecutive columns; a group is cast from the pose at its instant and its points are in the
    sensor frame of that instant and carry that time, exactly.

    Args:
        scene: the world.
        sensor: the LiDAR (beams x azimuths).
        pose_at: time (s) -> (4, 4) ``T_world_sensor``.
        start_s: time of the sweep's first column (s), the cloud's stamp.
        sweep_s: duration of the sweep (s), >= 0 (0: a global shutter).
        rng: source of the noise and dropout.
        noise: add range noise and dropout.
        slices: time steps of the sweep (1..num_azimuths).

    Returns:
        ``points`` (N, 3) float32 (m), each in the sensor frame of its own instant, and
        ``times_s`` (N,) float64 seconds after ``start_s``, non-decreasing.
    """
    if not isinstance(sensor, SpinningLidar):
        raise InputError('scan_sweep: a rolling shutter needs a SpinningLidar')
    if not sweep_s >= 0.0 or not 1 <= slices:
        raise InputError(f'scan_sweep: bad sweep {sweep_s} s or slices {slices}')
    rays = sensor.ray_directions().reshape(sensor.num_beams, sensor.num_azimuths, 3)
    bounds = np.linspace(0, sensor.num_azimuths, min(slices, sensor.num_azimuths) + 1)
    bounds = np.unique(np.rint(bounds).astype(int))
    points, times = [], []
    for first, end in itertools.pairwise(bounds):
        time_s = sweep_s * first / sensor.num_azimuths
        group = rays[:, first:end].reshape(-1, 3)
        cloud = _scan_rays(scene, sensor, group, pose_at(start_s + time_s), rng, noise)
        points.append(cloud)
        times.append(np.full(len(cloud), time_s))
    return np.concatenate(points).astype(np.float32), np.concatenate(times)
