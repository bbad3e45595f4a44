"""Analytic scenes, range sensors and ray casting for simulated scan sequences (ROS-free).

A :class:`Scene` is a union of analytic primitives (oriented boxes, spheres, capped cylinders,
infinite planes). :func:`cast_rays` returns, per ray, the distance to the nearest surface, so
occlusion follows from taking the nearest hit over all primitives. A sensor (:class:`DepthCamera`,
:class:`SpinningLidar`) supplies unit ray directions in its own frame and a range noise model;
:func:`scan` turns a sensor pose ``T_world_sensor`` into a noisy cloud in the sensor frame (a
global shutter: every ray at one instant). :func:`scan_sweep` is a rolling shutter: a spinning
LiDAR's columns are fired over the sweep, each from the pose of its own instant, and every point
comes with its time after the sweep's start (the ``t`` field of an Ouster driver).

Two scenarios are built here: ``turntable`` (objects of about a metre seen by a depth camera
that orbits them, the paper's object scale) and ``street`` (buildings, poles, trees and parked
cars swept by a 16-beam LiDAR driving a curved road, metres). Everything is deterministic
given the seed.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ropnet_core.errors import InputError

__all__ = [
    'SCENARIOS',
    'Box',
    'Cylinder',
    'DepthCamera',
    'Plane',
    'Scenario',
    'Scene',
    'Sphere',
    'SpinningLidar',
    'cast_rays',
    'look_at',
    'make_scenario',
    'scan',
    'scan_sweep',
    'street_scenario',
    'turntable_scenario',
]

_EPS = 1e-9
"""Smallest accepted ray parameter (m): hits at the origin itself are ignored."""
_RAY_CHUNK = 8192
"""Rays cast at once; bounds the (primitives, rays) temporaries to a few tens of MB."""


# ---------------------------------------------------------------------------------------------
# Primitives
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Box:
    """An oriented box.

    Attributes:
        center: (3,) centre in the world (m).
        half_extents: (3,) half side lengths along the box axes (m), all > 0.
        rotation: (3,3) ``R_world_box``; its columns are the box axes in the world.
    """

    center: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...] = ((1, 0, 0), (0, 1, 0), (0, 0, 1))


@dataclass(frozen=True)
class Sphere:
    """A sphere: ``center`` (3,) in m and ``radius`` > 0 in m."""

    center: tuple[float, float, float]
    radius: float


@dataclass(frozen=True)
class Cylinder:
    """A capped (solid) cylinder.

    Attributes:
        base: (3,) centre of the bottom cap (m).
        axis: (3,) direction from the bottom to the top cap (normalised on use).
        radius: radius (m), > 0.
        height: distance between the caps (m), > 0.
    """

    base: tuple[float, float, float]
    axis: tuple[float, float, float]
    radius: float
    height: float


@dataclass(frozen=True)
class Plane:
    """An infinite plane through ``point`` (3,) with ``normal`` (3,), both in the world (m)."""

    point: tuple[float, float, float]
    normal: tuple[float, float, float]


Primitive = Box | Sphere | Cylinder | Plane


class Scene:
    """A union of primitives, stacked per type so that rays are cast against all at once.

    Args:
        primitives: boxes, spheres, cylinders and planes, in any order.

    Raises:
        InputError: a size is not positive or finite, or a direction is zero.
    """

    def __init__(self, primitives: list[Primitive] | tuple[Primitive, ...]) -> None:
        self.primitives: tuple[Primitive, ...] = tuple(primitives)
        boxes = [p for p in self.primitives if isinstance(p, Box)]
        spheres = [p for p in self.primitives if isinstance(p, Sphere)]
        cylinders = [p for p in self.primitives if isinstance(p, Cylinder)]
        planes = [p for p in self.primitives if isinstance(p, Plane)]

        self.box_centers = _stack([b.center for b in boxes], (0, 3))
        self.box_half_extents = _stack([b.half_extents for b in boxes], (0, 3))
        self.box_rotations = _stack([b.rotation for b in boxes], (0, 3, 3))
        self.sphere_centers = _stack([s.center for s in spheres], (0, 3))
        self.sphere_radii = _stack([s.radius for s in spheres], (0,))
        self.cylinder_bases = _stack([c.base for c in cylinders], (0, 3))
        self.cylinder_axes = _unit_rows(_stack([c.axis for c in cylinders], (0, 3)), 'axis')
        self.cylinder_radii = _stack([c.radius for c in cylinders], (0,))
        self.cylinder_heights = _stack([c.height for c in cylinders], (0,))
        self.plane_points = _stack([p.point for p in planes], (0, 3))
        self.plane_normals = _unit_rows(_stack([p.normal for p in planes], (0, 3)), 'normal')

        for name in ('box_half_extents', 'sphere_radii', 'cylinder_radii', 'cylinder_heights'):
            values = getattr(self, name)
            if not np.all(np.isfinite(values) & (values > 0)):
                raise InputError(f'Scene: every {name} must be finite and > 0')
        # Bounding spheres let cast_rays skip primitives beyond the sensor's maximum range.
        self.box_bounds = np.linalg.norm(self.box_half_extents, axis=1)
        self.cylinder_centers = (
            self.cylinder_bases + 0.5 * self.cylinder_heights[:, None] * self.cylinder_axes
        )
        self.cylinder_bounds = np.hypot(self.cylinder_radii, 0.5 * self.cylinder_heights)

    def __len__(self) -> int:
        return len(self.primitives)


def _stack(rows: list, empty_shape: tuple[int, ...]) -> np.ndarray:
    if not rows:
        return np.zeros(empty_shape, dtype=np.float64)
    return np.asarray(rows, dtype=np.float64).reshape((len(rows),) + empty_shape[1:])


def _unit_rows(vectors: np.ndarray, name: str) -> np.ndarray:
    norms = np.linalg.norm(vectors, axis=-1, keepdims=True)
    if np.any(~np.isfinite(norms) | (norms < 1e-12)):
        raise InputError(f'Scene: every {name} must be a finite non-zero vector')
    return vectors / np.maximum(norms, 1e-12)


# ---------------------------------------------------------------------------------------------
# Ray casting: each function returns (P, R) hit distances, inf where a ray misses
# ---------------------------------------------------------------------------------------------


def _safe_reciprocal(values: np.ndarray) -> np.ndarray:
    """1 / values with exact zeros nudged (keeping the sign convention +0 -> +tiny)."""
    nudged = np.where(values >= 0, np.maximum(values, 1e-300), np.minimum(values, -1e-300))
    return 1.0 / nudged


def _hit_boxes(
    origin: np.ndarray, directions: np.ndarray, scene: Scene, keep: np.ndarray
) -> np.ndarray:
    rotations, centers, half = (
        scene.box_rotations[keep],
        scene.box_centers[keep],
        scene.box_half_extents[keep],
    )
    # Slab test in each box's own frame: o' = R^T (o - c), d' = R^T d.
    local_origin = np.einsum('pji,pj->pi', rotations, origin[None, :] - centers)
    local_dirs = np.einsum('rj,pji->pri', directions, rotations)
    inv = _safe_reciprocal(local_dirs)
    t_low = (-half[:, None, :] - local_origin[:, None, :]) * inv
    t_high = (half[:, None, :] - local_origin[:, None, :]) * inv
    t_enter = np.minimum(t_low, t_high).max(axis=-1)
    t_exit = np.maximum(t_low, t_high).min(axis=-1)
    t_hit = np.where(t_enter > _EPS, t_enter, t_exit)
    return np.where((t_exit >= t_enter) & (t_hit > _EPS), t_hit, np.inf)


def _smallest_positive_root(
    a: np.ndarray, b_half: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Both roots of ``a t^2 + 2 b_half t + c = 0`` (inf where there is none), nearer first."""
    disc = b_half * b_half - a * c
    ok = (disc >= 0) & (a > 1e-18)
    sqrt_disc = np.sqrt(np.where(ok, disc, 0.0))
    a_safe = np.where(ok, a, 1.0)
    near = np.where(ok, (-b_half - sqrt_disc) / a_safe, np.inf)
    far = np.where(ok, (-b_half + sqrt_disc) / a_safe, np.inf)
    return near, far


def _hit_spheres(
    origin: np.ndarray, directions: np.ndarray, scene: Scene, keep: np.ndarray
) -> np.ndarray:
    offset = origin[None, :] - scene.sphere_centers[keep]
    b_half = directions @ offset.T
    c = np.sum(offset * offset, axis=1) - scene.sphere_radii[keep] ** 2
    near, far = _smallest_positive_root(np.ones_like(b_half), b_half, c[None, :])
    t_hit = np.where(near > _EPS, near, np.where(far > _EPS, far, np.inf))
    return t_hit.T


def _hit_cylinders(
    origin: np.ndarray, directions: np.ndarray, scene: Scene, keep: np.ndarray
) -> np.ndarray:
    axes, radii, heights = (
        scene.cylinder_axes[keep],
        scene.cylinder_radii[keep],
        scene.cylinder_heights[keep],
    )
    offset = origin[None, :] - scene.cylinder_bases[keep]
    offset_axial = np.sum(offset * axes, axis=1)
    offset_perp = offset - offset_axial[:, None] * axes
    dir_axial = directions @ axes.T
    # (R, P, 3) perpendicular parts of the directions; the lateral surface is a quadric in t.
    dir_perp = directions[:, None, :] - dir_axial[:, :, None] * axes[None, :, :]
    a = np.sum(dir_perp * dir_perp, axis=-1)
    b_half = np.sum(dir_perp * offset_perp[None, :, :], axis=-1)
    c = np.sum(offset_perp * offset_perp, axis=1) - radii**2
    near, far = _smallest_positive_root(a, b_half, np.broadcast_to(c, a.shape))
    best = np.full(a.shape, np.inf)
    for t_side in (near, far):
        axial = offset_axial[None, :] + t_side * dir_axial
        ok = np.isfinite(t_side) & (t_side > _EPS) & (axial >= 0) & (axial <= heights[None, :])
        best = np.where(ok, np.minimum(best, t_side), best)
    inv_axial = _safe_reciprocal(dir_axial)
    for cap_height in (np.zeros_like(heights), heights):
        t_cap = (cap_height[None, :] - offset_axial[None, :]) * inv_axial
        radial = offset_perp[None, :, :] + t_cap[:, :, None] * dir_perp
        inside = np.sum(radial * radial, axis=-1) <= (radii**2)[None, :]
        ok = np.isfinite(t_cap) & (t_cap > _EPS) & inside
        best = np.where(ok, np.minimum(best, t_cap), best)
    return best.T


def _hit_planes(origin: np.ndarray, directions: np.ndarray, scene: Scene) -> np.ndarray:
    normals = scene.plane_normals
    numerator = np.sum(normals * (scene.plane_points - origin[None, :]), axis=1)
    t_hit = numerator[:, None] * _safe_reciprocal(normals @ directions.T)
    return np.where(np.isfinite(t_hit) & (t_hit > _EPS), t_hit, np.inf)


def cast_rays(
    scene: Scene, origin: np.ndarray, directions: np.ndarray, max_range_m: float = math.inf
) -> np.ndarray:
    """Distance from ``origin`` to the nearest surface along each ray.

    Args:
        scene: the primitives.
        origin: (3,) common origin of the rays in the world (m).
        directions: (R,3) unit directions in the world.
        max_range_m: primitives whose bounding sphere lies beyond this range are skipped; a hit
            farther than it may then be missed (callers drop such ranges anyway).

    Returns:
        (R,) float64 distances along the rays (m); ``inf`` where a ray hits nothing.

    Raises:
        InputError: wrong shapes or non-finite values.
    """
    origin = np.asarray(origin, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise InputError(f'cast_rays: origin must be a finite (3,) array, got {origin.shape}')
    if directions.ndim != 2 or directions.shape[1] != 3 or not np.all(np.isfinite(directions)):
        raise InputError(
            f'cast_rays: directions must be a finite (R, 3) array, got {directions.shape}'
        )

    def near(centers: np.ndarray, bounds: np.ndarray) -> np.ndarray:
        return np.linalg.norm(centers - origin[None, :], axis=1) - bounds <= max_range_m

    keep_boxes = near(scene.box_centers, scene.box_bounds)
    keep_spheres = near(scene.sphere_centers, scene.sphere_radii)
    keep_cylinders = near(scene.cylinder_centers, scene.cylinder_bounds)

    ranges = np.full(len(directions), np.inf)
    # Near-parallel rays give huge (finite or inf) parameters by design; they never win the min.
    with np.errstate(over='ignore', invalid='ignore'):
        for start in range(0, len(directions), _RAY_CHUNK):
            ranges[start : start + _RAY_CHUNK] = _nearest_hits(
                scene,
                origin,
                directions[start : start + _RAY_CHUNK],
                keep_boxes,
                keep_spheres,
                keep_cylinders,
            )
    return ranges


def _nearest_hits(
    scene: Scene,
    origin: np.ndarray,
    chunk: np.ndarray,
    keep_boxes: np.ndarray,
    keep_spheres: np.ndarray,
    keep_cylinders: np.ndarray,
) -> np.ndarray:
    """(R,) nearest hit distance (m) of the rays ``chunk`` (R,3) over the kept primitives."""
    best = np.full(len(chunk), np.inf)
    candidates = []
    if keep_boxes.any():
        candidates.append(_hit_boxes(origin, chunk, scene, keep_boxes))
    if keep_spheres.any():
        candidates.append(_hit_spheres(origin, chunk, scene, keep_spheres))
    if keep_cylinders.any():
        candidates.append(_hit_cylinders(origin, chunk, scene, keep_cylinders))
    if len(scene.plane_normals):
        candidates.append(_hit_planes(origin, chunk, scene))
    for hits in candidates:
        best = np.minimum(best, hits.min(axis=0))
    return best


# ---------------------------------------------------------------------------------------------
# Sensors
# ---------------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------------
# Poses and scenarios
# ---------------------------------------------------------------------------------------------


def look_at(
    eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """Pose of an optical-frame camera (x right, y down, z forward) at ``eye`` facing ``target``.

    Args:
        eye: (3,) camera position in the world (m).
        target: (3,) point on the optical axis (m).
        up: (3,) world direction that appears upwards in the image; not parallel to the axis.

    Returns:
        (4,4) float64 ``T_world_sensor``.
    """
    forward = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def _rotation_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _as_tuple(values: np.ndarray) -> tuple:
    return tuple(np.asarray(values, dtype=np.float64).tolist())


@dataclass(frozen=True)
class Scenario:
    """A scene, a sensor and the sensor's trajectory through it.

    Attributes:
        name: scenario name (``turntable`` or ``street``).
        scene: the world.
        sensor: the range sensor.
        pose_at: time since the first frame (s) -> (4,4) ``T_world_sensor``.
        description: one line for logs and bag metadata.
        rolling_shutter: a spinning LiDAR sweeps over the frame period (:func:`scan_sweep`)
            instead of scanning at one instant.
    """

    name: str
    scene: Scene
    sensor: Sensor
    pose_at: Callable[[float], np.ndarray] = field(repr=False)
    description: str = ''
    rolling_shutter: bool = False


def turntable_scenario(
    seed: int = 0, sensor: DepthCamera | None = None, speed_deg_s: float = 30.0
) -> Scenario:
    """Objects on a turntable seen by a depth camera, as the camera orbiting the table.

    A disc of 0.3 m radius carries three to five random boxes, spheres and cylinders (8-35 cm);
    the world frame is the table's (z up, origin at the centre of its top). The camera orbits at
    0.9 m and 0.45 m height, bobbing by 5 cm, always facing a point 10 cm above the centre.

    Args:
        seed: seeds the object layout.
        sensor: camera model (default :class:`DepthCamera`, 160x120).
        speed_deg_s: turntable speed (deg/s); 3 deg between frames at 10 Hz by default.
    """
    rng = np.random.default_rng([seed, 1])
    primitives: list[Primitive] = [
        Cylinder(base=(0.0, 0.0, -0.03), axis=(0.0, 0.0, 1.0), radius=0.3, height=0.03)
    ]
    num_objects = int(rng.integers(3, 6))
    angles = rng.permutation(np.linspace(0, 2 * math.pi, num_objects, endpoint=False))
    for index, angle in enumerate(angles + rng.uniform(0, 2 * math.pi)):
        radius = rng.uniform(0.08, 0.18)
        x, y = radius * math.cos(angle), radius * math.sin(angle)
        kind = ('box', 'sphere', 'cylinder')[(index + int(rng.integers(3))) % 3]
        if kind == 'box':
            half = rng.uniform(0.04, 0.12, size=3)
            yaw = rng.uniform(0, math.pi)
            primitives.append(
                Box(
                    center=(x, y, half[2]),
                    half_extents=_as_tuple(half),
                    rotation=_as_tuple(_rotation_z(yaw)),
                )
            )
        elif kind == 'sphere':
            r = rng.uniform(0.05, 0.09)
            primitives.append(Sphere(center=(x, y, r + rng.uniform(0.0, 0.1)), radius=r))
        else:
            tilt = rng.normal(0.0, 0.15, size=2)
            primitives.append(
                Cylinder(
                    base=(x, y, 0.0),
                    axis=(tilt[0], tilt[1], 1.0),
                    radius=rng.uniform(0.025, 0.06),
                    height=rng.uniform(0.15, 0.35),
                )
            )
    scene = Scene(primitives)
    start_angle = rng.uniform(0, 2 * math.pi)
    speed = math.radians(speed_deg_s)
    target = np.array([0.0, 0.0, 0.1])

    def pose_at(time_s: float) -> np.ndarray:
        angle = start_angle + speed * time_s
        height = 0.45 + 0.05 * math.sin(2 * math.pi * time_s / 8.0)
        eye = np.array([0.9 * math.cos(angle), 0.9 * math.sin(angle), height])
        return look_at(eye, target)

    return Scenario(
        name='turntable',
        scene=scene,
        sensor=sensor or DepthCamera(),
        pose_at=pose_at,
        description=f'turntable: {num_objects} objects, {speed_deg_s:g} deg/s',
    )


def street_scenario(
    seed: int = 0,
    duration_s: float = 10.0,
    sensor: SpinningLidar | None = None,
    speed_m_s: float = 3.0,
    sway_deg: float = 0.0,
    sway_period_s: float = 4.0,
) -> Scenario:
    """A street swept by a LiDAR on a car that weaves along it.

    The road runs along the world x axis on a ground plane (z = 0); buildings (boxes, 8-20 m off
    the centre line), poles and trees (cylinders, spheres) and parked cars (boxes) line it over
    the whole drive plus 45 m either side. The sensor rides 1.8 m high, forward at
    ``speed_m_s`` while weaving +-2.5 m with a 40 m period, facing along its path (yaw up to
    about +-21 deg) with a slight pitch and roll from the suspension. ``sway_deg`` adds a yaw
    sway of the sensor, ``sway_deg * sin(2 pi t / sway_period_s)`` (a turning sensor head): an
    angular velocity that changes from sweep to sweep, which a rolling shutter skews differently
    in every frame.

    Args:
        seed: seeds the street layout.
        duration_s: length of the drive (s); the street is built long enough for it.
        sensor: LiDAR model (default :class:`SpinningLidar`, 16 x 900).
        speed_m_s: forward speed (m/s).
        sway_deg: amplitude of the sensor's yaw sway (deg); 0: none.
        sway_period_s: period of the sway (s), > 0.
    """
    if not sway_period_s > 0:
        raise InputError(f'sway_period_s must be > 0, got {sway_period_s}')
    rng = np.random.default_rng([seed, 2])
    x_start, x_end = -45.0, speed_m_s * max(duration_s, 0.0) + 45.0
    primitives: list[Primitive] = [Plane(point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0))]
    for side in (-1.0, 1.0):
        x = x_start + rng.uniform(0, 6)
        while x < x_end:
            length, depth, height = rng.uniform(6, 16), rng.uniform(6, 12), rng.uniform(4, 15)
            offset = rng.uniform(8.0, 12.0) + 0.5 * depth
            yaw = rng.normal(0.0, 0.05)
            primitives.append(
                Box(
                    center=(x + 0.5 * length, side * offset, 0.5 * height),
                    half_extents=(0.5 * length, 0.5 * depth, 0.5 * height),
                    rotation=_as_tuple(_rotation_z(yaw)),
                )
            )
            x += length + rng.uniform(1.5, 8.0)
        x = x_start + rng.uniform(0, 10)
        while x < x_end:
            offset = side * rng.uniform(5.5, 6.5)
            if rng.random() < 0.5:
                primitives.append(
                    Cylinder(
                        base=(x, offset, 0.0),
                        axis=(0.0, 0.0, 1.0),
                        radius=rng.uniform(0.08, 0.15),
                        height=rng.uniform(4.0, 7.0),
                    )
                )
            else:
                trunk = rng.uniform(2.0, 3.5)
                crown = rng.uniform(1.0, 1.8)
                primitives.append(
                    Cylinder(
                        base=(x, offset, 0.0),
                        axis=(0.0, 0.0, 1.0),
                        radius=rng.uniform(0.15, 0.3),
                        height=trunk,
                    )
                )
                primitives.append(Sphere(center=(x, offset, trunk + 0.8 * crown), radius=crown))
            x += rng.uniform(7.0, 14.0)
        x = x_start + rng.uniform(0, 8)
        while x < x_end:
            if rng.random() < 0.6:
                length = rng.uniform(3.8, 4.8)
                primitives.append(
                    Box(
                        center=(x, side * rng.uniform(4.5, 4.8), 0.75),
                        half_extents=(0.5 * length, 0.9, 0.75),
                        rotation=_as_tuple(_rotation_z(rng.normal(0.0, 0.04))),
                    )
                )
            x += rng.uniform(6.0, 15.0)
    scene = Scene(primitives)
    amplitude, period = 2.5, 40.0
    phase = rng.uniform(0, 2 * math.pi)
    wave = 2 * math.pi / period

    def pose_at(time_s: float) -> np.ndarray:
        x = speed_m_s * time_s
        y = amplitude * math.sin(wave * x + phase)
        yaw = math.atan(amplitude * wave * math.cos(wave * x + phase))
        yaw += math.radians(sway_deg) * math.sin(2 * math.pi * time_s / sway_period_s)
        pitch = 0.01 * math.sin(2 * math.pi * time_s / 3.0)
        roll = 0.01 * math.sin(2 * math.pi * time_s / 2.3)
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        rot_x = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        rot_y = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        pose = np.eye(4)
        pose[:3, :3] = _rotation_z(yaw) @ rot_y @ rot_x
        pose[:3, 3] = (x, y, 1.8)
        return pose

    return Scenario(
        name='street',
        scene=scene,
        sensor=sensor or SpinningLidar(),
        pose_at=pose_at,
        description=f'street: {len(primitives)} primitives, {speed_m_s:g} m/s'
        + (f', yaw sway {sway_deg:g} deg / {sway_period_s:g} s' if sway_deg else ''),
    )


SCENARIOS: tuple[str, ...] = ('turntable', 'street')
"""Names accepted by :func:`make_scenario`."""


def make_scenario(
    name: str,
    seed: int = 0,
    duration_s: float = 10.0,
    rolling_shutter: bool = False,
    speed_m_s: float | None = None,
    sway_deg: float = 0.0,
) -> Scenario:
    """The named scenario with its default sensor.

    Args:
        name: one of :data:`SCENARIOS`.
        seed: layout seed.
        duration_s: length of the sequence (s); sizes the street.
        rolling_shutter: the street's LiDAR sweeps over the frame period (street only).
        speed_m_s: the street's forward speed (m/s); None: its default (street only).
        sway_deg: the street's sensor yaw sway (deg, period 4 s; street only).

    Raises:
        InputError: unknown name, or a street option for the turntable.
    """
    if name == 'turntable':
        if rolling_shutter or speed_m_s is not None or sway_deg:
            raise InputError(
                'rolling_shutter, speed_m_s and sway_deg are options of the street scene'
            )
        return turntable_scenario(seed)
    if name == 'street':
        speed = {} if speed_m_s is None else {'speed_m_s': float(speed_m_s)}
        scenario = street_scenario(seed, duration_s=duration_s, sway_deg=sway_deg, **speed)
        if rolling_shutter:
            scenario = dataclasses.replace(
                scenario,
                rolling_shutter=True,
                description=scenario.description + ', rolling shutter',
            )
        return scenario
    raise InputError(f'unknown scene {name!r}; choose one of {list(SCENARIOS)}')
