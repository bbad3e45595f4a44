"""Analytic scene primitives (oriented boxes, spheres, capped cylinders, infinite planes) and
:class:`Scene`, their union stacked into arrays for ray casting (ROS-free).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ropnet_core.errors import InputError

__all__ = ['Box', 'Cylinder', 'Plane', 'Primitive', 'Scene', 'Sphere']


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
