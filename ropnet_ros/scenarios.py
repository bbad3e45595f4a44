"""Scenarios: a scene, a sensor and its trajectory (ROS-free), deterministic given the seed.

``turntable``: objects of about a metre seen by a depth camera that orbits them, the paper's
object scale. ``street``: buildings, poles, trees and parked cars swept by a 16-beam LiDAR
driving a curved road, metres.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ropnet_core.errors import InputError
from ropnet_ros.scene_primitives import Box, Cylinder, Plane, Primitive, Scene, Sphere
from ropnet_ros.sensors import DepthCamera, Sensor, SpinningLidar

__all__ = [
    'SCENARIOS',
    'Scenario',
    'look_at',
    'make_scenario',
    'street_scenario',
    'turntable_scenario',
]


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


def _turntable_object(rng: np.random.Generator, index: int, angle: float) -> Primitive:
    """A random box, sphere or cylinder standing on the table in direction ``angle`` (rad)."""
    radius = rng.uniform(0.08, 0.18)
    x, y = radius * math.cos(angle), radius * math.sin(angle)
    kind = ('box', 'sphere', 'cylinder')[(index + int(rng.integers(3))) % 3]
    if kind == 'box':
        half = rng.uniform(0.04, 0.12, size=3)
        yaw = rng.uniform(0, math.pi)
        return Box(
            center=(x, y, half[2]),
            half_extents=_as_tuple(half),
            rotation=_as_tuple(_rotation_z(yaw)),
        )
    if kind == 'sphere':
        r = rng.uniform(0.05, 0.09)
        return Sphere(center=(x, y, r + rng.uniform(0.0, 0.1)), radius=r)
    tilt = rng.normal(0.0, 0.15, size=2)
    return Cylinder(
        base=(x, y, 0.0),
        axis=(tilt[0], tilt[1], 1.0),
        radius=rng.uniform(0.025, 0.06),
        height=rng.uniform(0.15, 0.35),
    )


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
        primitives.append(_turntable_object(rng, index, angle))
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


def _buildings(
    rng: np.random.Generator, side: float, x_start: float, x_end: float
) -> list[Primitive]:
    """Boxes 8-20 m off the centre line on one ``side`` (-1 or +1) of the street."""
    buildings: list[Primitive] = []
    x = x_start + rng.uniform(0, 6)
    while x < x_end:
        length, depth, height = rng.uniform(6, 16), rng.uniform(6, 12), rng.uniform(4, 15)
        offset = rng.uniform(8.0, 12.0) + 0.5 * depth
        yaw = rng.normal(0.0, 0.05)
        buildings.append(
            Box(
                center=(x + 0.5 * length, side * offset, 0.5 * height),
                half_extents=(0.5 * length, 0.5 * depth, 0.5 * height),
                rotation=_as_tuple(_rotation_z(yaw)),
            )
        )
        x += length + rng.uniform(1.5, 8.0)
    return buildings


def _poles_and_trees(
    rng: np.random.Generator, side: float, x_start: float, x_end: float
) -> list[Primitive]:
    """Poles (thin cylinders) and trees (a trunk and a spherical crown) along the kerb."""
    items: list[Primitive] = []
    x = x_start + rng.uniform(0, 10)
    while x < x_end:
        offset = side * rng.uniform(5.5, 6.5)
        if rng.random() < 0.5:
            items.append(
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
            items.append(
                Cylinder(
                    base=(x, offset, 0.0),
                    axis=(0.0, 0.0, 1.0),
                    radius=rng.uniform(0.15, 0.3),
                    height=trunk,
                )
            )
            items.append(Sphere(center=(x, offset, trunk + 0.8 * crown), radius=crown))
        x += rng.uniform(7.0, 14.0)
    return items


def _parked_cars(
    rng: np.random.Generator, side: float, x_start: float, x_end: float
) -> list[Primitive]:
    """Car-sized boxes parked along one side of the road."""
    cars: list[Primitive] = []
    x = x_start + rng.uniform(0, 8)
    while x < x_end:
        if rng.random() < 0.6:
            length = rng.uniform(3.8, 4.8)
            cars.append(
                Box(
                    center=(x, side * rng.uniform(4.5, 4.8), 0.75),
                    half_extents=(0.5 * length, 0.9, 0.75),
                    rotation=_as_tuple(_rotation_z(rng.normal(0.0, 0.04))),
                )
            )
        x += rng.uniform(6.0, 15.0)
    return cars


def _weaving_drive(
    speed_m_s: float, phase: float, sway_deg: float, sway_period_s: float
) -> Callable[[float], np.ndarray]:
    """``time_s -> T_world_sensor`` of a sensor 1.8 m high weaving +-2.5 m with a 40 m period."""
    amplitude, period = 2.5, 40.0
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

    return pose_at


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
        primitives += _buildings(rng, side, x_start, x_end)
        primitives += _poles_and_trees(rng, side, x_start, x_end)
        primitives += _parked_cars(rng, side, x_start, x_end)
    scene = Scene(primitives)
    pose_at = _weaving_drive(speed_m_s, rng.uniform(0, 2 * math.pi), sway_deg, sway_period_s)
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
