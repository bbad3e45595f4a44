"""Triangle-mesh primitives: swept rings capped by fans, solids of revolution, extrusions,
boxes, and the rotations that place them.

Every mesh is closed and its faces wind counter-clockwise seen from outside.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ropnet_core.errors import InputError

__all__ = [
    'Mesh',
    'box',
    'capsule',
    'cone',
    'cylinder',
    'cylinder_between',
    'extrude',
    'frustum',
    'hollow_profile',
    'random_rotation',
    'revolve',
    'rotation',
    'rotation_y_to',
    'sphere',
    'star_polygon',
    'sweep_arc',
    'torus',
    'tube',
]


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh whose faces wind counter-clockwise seen from outside.

    Attributes:
        vertices: (V, 3) float64.
        faces: (F, 3) int64 vertex indices.
    """

    vertices: np.ndarray
    faces: np.ndarray

    def transformed(
        self,
        rotation: np.ndarray | None = None,
        translation: Sequence[float] | np.ndarray | None = None,
        scale: Sequence[float] | np.ndarray | float | None = None,
    ) -> Mesh:
        """``v -> rotation @ (scale * v) + translation``; positive scales keep the orientation."""
        vertices = self.vertices
        if scale is not None:
            vertices = vertices * np.asarray(scale, dtype=np.float64)
        if rotation is not None:
            vertices = vertices @ np.asarray(rotation, dtype=np.float64).T
        if translation is not None:
            vertices = vertices + np.asarray(translation, dtype=np.float64)
        return Mesh(vertices, self.faces)

    @staticmethod
    def concat(meshes: Sequence[Mesh]) -> Mesh:
        """One mesh holding all parts (overlapping parts are kept as they are)."""
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return Mesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.faces + offset for m, offset in zip(meshes, offsets)]),
        )


def tube(
    rings: np.ndarray,
    start: np.ndarray | None = None,
    end: np.ndarray | None = None,
    wrap: bool = False,
) -> Mesh:
    """Mesh through closed vertex rings, optionally capped by fans or wrapped into a loop.

    Each ring must run counter-clockwise about the direction in which the rings progress
    (right-hand rule); the faces then face outwards.

    Args:
        rings: (R, C, 3) ring vertices.
        start: (3,) apex of the fan closing the first ring (e.g. a pole or a cap centre).
        end: (3,) apex of the fan closing the last ring.
        wrap: connect the last ring back to the first (a torus).
    """
    num_rings, ring_size = rings.shape[:2]
    index = np.arange(num_rings * ring_size).reshape(num_rings, ring_size)
    next_col = np.roll(index, -1, axis=1)
    rows = num_rings if wrap else num_rings - 1
    a = index[:rows]
    b = next_col[:rows]
    c = np.roll(next_col, -1, axis=0)[:rows]
    d = np.roll(index, -1, axis=0)[:rows]
    faces = [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    vertices = [rings.reshape(-1, 3)]
    apex = num_rings * ring_size
    if start is not None:
        fan = np.full(ring_size, apex)
        faces.append(np.stack([fan, next_col[0], index[0]], -1))
        vertices.append(np.asarray(start, dtype=np.float64)[None])
        apex += 1
    if end is not None:
        fan = np.full(ring_size, apex)
        faces.append(np.stack([fan, index[-1], next_col[-1]], -1))
        vertices.append(np.asarray(end, dtype=np.float64)[None])
    return Mesh(
        np.concatenate(vertices).astype(np.float64), np.concatenate(faces).astype(np.int64)
    )


def revolve(profile: Sequence[Sequence[float]], segments: int = 32, closed: bool = False) -> Mesh:
    """Solid of revolution about +y.

    Args:
        profile: (K, 2) points (r, y) running counter-clockwise around the solid's cross-section
            in the (r, y) half-plane. Open profiles start and end on the axis (r = 0, the poles);
            closed ones (``closed=True``) stay off the axis and make a ring (torus, shade).
        segments: vertices per ring.
        closed: the profile is a loop that does not touch the axis.
    """
    profile = np.asarray(profile, dtype=np.float64)
    theta = 2.0 * np.pi * np.arange(segments) / segments
    # (cos, -sin) in (x, z) turns counter-clockwise about +y.
    cos, sin = np.cos(theta), -np.sin(theta)
    ring_points = profile if closed else profile[1:-1]
    r, y = ring_points[:, :1], ring_points[:, 1:]
    rings = np.stack([r * cos, np.broadcast_to(y, (r * cos).shape), r * sin], -1)
    if closed:
        return tube(rings, wrap=True)
    return tube(rings, start=(0.0, profile[0, 1], 0.0), end=(0.0, profile[-1, 1], 0.0))


def sweep_arc(loop: Sequence[Sequence[float]], angle: float, steps: int) -> Mesh:
    """A closed, convex (r, y) cross-section swept about +y over ``[0, angle]`` rad, capped."""
    loop = np.asarray(loop, dtype=np.float64)[::-1]  # sweeping turns the (r, y) plane's sense
    theta = np.linspace(0.0, angle, steps + 1)[:, None]
    rings = np.stack(
        [
            loop[None, :, 0] * np.cos(theta),
            np.broadcast_to(loop[None, :, 1], (steps + 1, len(loop))),
            -loop[None, :, 0] * np.sin(theta),
        ],
        -1,
    )
    r0, y0 = loop.mean(axis=0)
    return tube(
        rings,
        start=(r0, y0, 0.0),
        end=(r0 * np.cos(angle), y0, -r0 * np.sin(angle)),
    )


_AXIS_ORDER = {'z': (0, 1, 2), 'x': (2, 0, 1), 'y': (1, 2, 0)}


def extrude(
    polygon: Sequence[Sequence[float]],
    c0: float,
    c1: float,
    axis: str = 'z',
    centre: Sequence[float] | None = None,
) -> Mesh:
    """Prism of a polygon star-shaped about ``centre`` (default: its vertex mean).

    Args:
        polygon: (K, 2) vertices (a, b) in either winding. (a, b, c) is right-handed: for
            ``axis='z'`` (a, b) = (x, y), for ``'x'`` (y, z), for ``'y'`` (z, x).
        c0: start of the extrusion along ``axis`` (c0 < c1).
        c1: end of the extrusion.
        axis: extrusion axis.
        centre: (2,) point from which every polygon vertex is visible; the caps fan from it.
    """
    polygon = np.asarray(polygon, dtype=np.float64)
    a, b = polygon[:, 0], polygon[:, 1]
    if np.dot(a, np.roll(b, -1)) - np.dot(np.roll(a, -1), b) < 0.0:
        polygon = polygon[::-1]
    centre = polygon.mean(axis=0) if centre is None else np.asarray(centre, dtype=np.float64)
    spoke, next_spoke = polygon - centre, np.roll(polygon, -1, axis=0) - centre
    if (spoke[:, 0] * next_spoke[:, 1] - spoke[:, 1] * next_spoke[:, 0] < -1e-12).any():
        raise InputError(f'polygon is not star-shaped about {centre}: its caps would fold')
    count = len(polygon)
    rings = np.stack(
        [
            np.concatenate([polygon, np.full((count, 1), c0)], 1),
            np.concatenate([polygon, np.full((count, 1), c1)], 1),
        ]
    )
    order = _AXIS_ORDER[axis]
    return tube(
        rings[..., order],
        start=np.array([*centre, c0])[list(order)],
        end=np.array([*centre, c1])[list(order)],
    )


def box(centre: Sequence[float], size: Sequence[float]) -> Mesh:
    """Axis-aligned box of ``size`` (3,) about ``centre`` (3,)."""
    cx, cy, cz = centre
    hx, hy, hz = np.asarray(size, dtype=np.float64) / 2.0
    square = [(cx - hx, cy - hy), (cx + hx, cy - hy), (cx + hx, cy + hy), (cx - hx, cy + hy)]
    return extrude(square, cz - hz, cz + hz, 'z')


def cylinder(radius: float, y0: float, y1: float, segments: int = 24) -> Mesh:
    """Cylinder about +y from ``y0`` to ``y1``."""
    return revolve([(0.0, y0), (radius, y0), (radius, y1), (0.0, y1)], segments)


def frustum(r0: float, r1: float, y0: float, y1: float, segments: int = 24) -> Mesh:
    """Truncated cone about +y (radius ``r0`` at ``y0``, ``r1`` at ``y1``)."""
    return revolve([(0.0, y0), (r0, y0), (r1, y1), (0.0, y1)], segments)


def cone(radius: float, height: float, segments: int = 24) -> Mesh:
    """Cone about +y, base at y = 0, apex at ``height``."""
    return revolve([(0.0, 0.0), (radius, 0.0), (0.0, height)], segments)


def sphere(radius: float, rings: int = 10, segments: int = 20) -> Mesh:
    """Sphere about the origin."""
    phi = np.linspace(-np.pi / 2, np.pi / 2, rings + 2)
    return revolve(np.stack([radius * np.cos(phi), radius * np.sin(phi)], 1), segments)


def capsule(radius: float, half_length: float, rings: int = 5, segments: int = 20) -> Mesh:
    """Capsule about +y: a cylinder of ``2 half_length`` between two hemispheres."""
    phi = np.linspace(-np.pi / 2, 0.0, rings + 1)
    lower = np.stack([radius * np.cos(phi), radius * np.sin(phi) - half_length], 1)
    upper = np.stack([lower[::-1, 0], -lower[::-1, 1]], 1)
    return revolve(np.concatenate([lower, upper]), segments)


def torus(major: float, minor: float, segments: int = 32, tube_segments: int = 12) -> Mesh:
    """Torus about +y, lying in the xz-plane."""
    phi = 2.0 * np.pi * np.arange(tube_segments) / tube_segments
    loop = np.stack([major + minor * np.cos(phi), minor * np.sin(phi)], 1)
    return revolve(loop, segments, closed=True)


def rotation(axis: str, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (rad) about a coordinate axis."""
    c, s = np.cos(angle), np.sin(angle)
    if axis == 'x':
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
    if axis == 'y':
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation drawn uniformly (a normalised Gaussian quaternion)."""
    quaternion = rng.normal(size=4)
    x, y, z, w = quaternion / np.linalg.norm(quaternion)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_y_to(direction: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking +y onto the unit vector ``direction`` (Rodrigues)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    cos = d[1]
    if cos < -1.0 + 1e-9:
        return rotation('x', np.pi)
    axis = np.array([d[2], 0.0, -d[0]])  # y x d
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + cos)


def cylinder_between(
    p0: Sequence[float], p1: Sequence[float], radius: float, segments: int = 16
) -> Mesh:
    """Cylinder of ``radius`` whose axis runs from ``p0`` to ``p1``."""
    p0_arr, p1_arr = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = p1_arr - p0_arr
    length = float(np.linalg.norm(axis))
    return cylinder(radius, 0.0, length, segments).transformed(rotation_y_to(axis), p0_arr)


def hollow_profile(
    heights: np.ndarray, radii: np.ndarray, wall: float, bottom: float
) -> np.ndarray:
    """(r, y) profile of an open vessel: outer wall up, rim, inner wall down to a thick bottom.

    Args:
        heights: (K,) increasing outer-wall heights, from 0 to the rim.
        radii: (K,) outer radii at ``heights``.
        wall: wall thickness (radial).
        bottom: height of the inner bottom.
    """
    inner_heights = np.linspace(heights[-1], bottom, len(heights))
    outer_at_inner = np.interp(inner_heights, heights, radii)
    inner_radii = np.maximum(outer_at_inner - wall, 0.3 * outer_at_inner)
    return np.concatenate(
        [
            [(0.0, 0.0)],
            np.stack([radii, heights], 1),
            np.stack([inner_radii, inner_heights], 1),
            [(0.0, bottom)],
        ]
    )


def star_polygon(rng: np.random.Generator, count: int, r_min: float, r_max: float) -> np.ndarray:
    """(count, 2) polygon star-shaped about the origin: jittered angles, random radii."""
    theta = 2.0 * np.pi * (np.arange(count) + rng.uniform(-0.35, 0.35, count)) / count
    radius = rng.uniform(r_min, r_max, count)
    return np.stack([radius * np.cos(theta), radius * np.sin(theta)], 1)
