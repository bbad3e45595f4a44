"""Procedural shape families written as a dataset in the ModelNet40 HDF5 layout.

Every shape is a closed, outward-oriented triangle mesh built with numpy from a few mesh
primitives (swept rings capped by fans), normalised into the unit sphere and sampled with 2048
area-weighted surface points carrying their face normals. Objects stand upright with +y up, like
ModelNet40's HDF5 files. A shape is a pure function of its family and seed.

Families cover unions of primitives, furniture-like assemblies, surfaces of revolution (tagged
symmetric, as ModelNet40's bottle, bowl, cup, lamp and vase are), extruded polygons,
superquadrics, smooth random blobs, thin plates and shells, stairs, brackets, pipes and vehicles.
About a quarter of them, of mixed kinds, are held out: they appear only in the test partition,
for the unseen-category protocol.

Command line: ``ropnet-make-dataset --output DIR [--train-per-family N] [--test-per-family N]
[--seed S] [--overwrite]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ropnet_core.data.modelnet import (
    HELD_OUT_NAMES_FILE,
    SHAPE_NAMES_FILE,
    SYMMETRIC_NAMES_FILE,
    write_split,
)
from ropnet_core.errors import DatasetError, InputError, RopnetError

__all__ = [
    'DEFAULT_TEST_PER_FAMILY',
    'DEFAULT_TRAIN_PER_FAMILY',
    'FAMILIES',
    'HELD_OUT_FAMILIES',
    'DatasetSummary',
    'Family',
    'Mesh',
    'build_mesh',
    'default_dataset_dir',
    'ensure_dataset',
    'family_names',
    'generate_dataset',
    'generate_shape',
    'main',
    'normalise_points',
    'sample_surface',
]

NUM_POINTS = 2048
DEFAULT_TRAIN_PER_FAMILY = 256
"""20 training families x 256 = 5,120 training shapes."""
DEFAULT_TEST_PER_FAMILY = 64
"""27 families x 64 = 1,728 test shapes."""
METADATA_FILE = 'procedural.json'
GENERATOR_VERSION = 1
_PARTITION_CODES = {'train': 0, 'test': 1}


# --------------------------------------------------------------------------------------------
# Meshes and primitives
# --------------------------------------------------------------------------------------------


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


def _tube(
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


def _revolve(profile: Sequence[Sequence[float]], segments: int = 32, closed: bool = False) -> Mesh:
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
        return _tube(rings, wrap=True)
    return _tube(rings, start=(0.0, profile[0, 1], 0.0), end=(0.0, profile[-1, 1], 0.0))


def _sweep_arc(loop: Sequence[Sequence[float]], angle: float, steps: int) -> Mesh:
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
    return _tube(
        rings,
        start=(r0, y0, 0.0),
        end=(r0 * np.cos(angle), y0, -r0 * np.sin(angle)),
    )


_AXIS_ORDER = {'z': (0, 1, 2), 'x': (2, 0, 1), 'y': (1, 2, 0)}
"""World x, y, z taken from polygon coordinates (a, b) and extrusion coordinate c."""


def _extrude(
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
    return _tube(
        rings[..., order],
        start=np.array([*centre, c0])[list(order)],
        end=np.array([*centre, c1])[list(order)],
    )


def _box(centre: Sequence[float], size: Sequence[float]) -> Mesh:
    """Axis-aligned box of ``size`` (3,) about ``centre`` (3,)."""
    cx, cy, cz = centre
    hx, hy, hz = np.asarray(size, dtype=np.float64) / 2.0
    square = [(cx - hx, cy - hy), (cx + hx, cy - hy), (cx + hx, cy + hy), (cx - hx, cy + hy)]
    return _extrude(square, cz - hz, cz + hz, 'z')


def _cylinder(radius: float, y0: float, y1: float, segments: int = 24) -> Mesh:
    """Cylinder about +y from ``y0`` to ``y1``."""
    return _revolve([(0.0, y0), (radius, y0), (radius, y1), (0.0, y1)], segments)


def _frustum(r0: float, r1: float, y0: float, y1: float, segments: int = 24) -> Mesh:
    """Truncated cone about +y (radius ``r0`` at ``y0``, ``r1`` at ``y1``)."""
    return _revolve([(0.0, y0), (r0, y0), (r1, y1), (0.0, y1)], segments)


def _cone(radius: float, height: float, segments: int = 24) -> Mesh:
    """Cone about +y, base at y = 0, apex at ``height``."""
    return _revolve([(0.0, 0.0), (radius, 0.0), (0.0, height)], segments)


def _sphere(radius: float, rings: int = 10, segments: int = 20) -> Mesh:
    """Sphere about the origin."""
    phi = np.linspace(-np.pi / 2, np.pi / 2, rings + 2)
    return _revolve(np.stack([radius * np.cos(phi), radius * np.sin(phi)], 1), segments)


def _capsule(radius: float, half_length: float, rings: int = 5, segments: int = 20) -> Mesh:
    """Capsule about +y: a cylinder of ``2 half_length`` between two hemispheres."""
    phi = np.linspace(-np.pi / 2, 0.0, rings + 1)
    lower = np.stack([radius * np.cos(phi), radius * np.sin(phi) - half_length], 1)
    upper = np.stack([lower[::-1, 0], -lower[::-1, 1]], 1)
    return _revolve(np.concatenate([lower, upper]), segments)


def _torus(major: float, minor: float, segments: int = 32, tube_segments: int = 12) -> Mesh:
    """Torus about +y, lying in the xz-plane."""
    phi = 2.0 * np.pi * np.arange(tube_segments) / tube_segments
    loop = np.stack([major + minor * np.cos(phi), minor * np.sin(phi)], 1)
    return _revolve(loop, segments, closed=True)


def _rotation(axis: str, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (rad) about a coordinate axis."""
    c, s = np.cos(angle), np.sin(angle)
    if axis == 'x':
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
    if axis == 'y':
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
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


def _rotation_y_to(direction: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking +y onto the unit vector ``direction`` (Rodrigues)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    cos = d[1]
    if cos < -1.0 + 1e-9:
        return _rotation('x', np.pi)
    axis = np.array([d[2], 0.0, -d[0]])  # y x d
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + cos)


def _cylinder_between(
    p0: Sequence[float], p1: Sequence[float], radius: float, segments: int = 16
) -> Mesh:
    """Cylinder of ``radius`` whose axis runs from ``p0`` to ``p1``."""
    p0_arr, p1_arr = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = p1_arr - p0_arr
    length = float(np.linalg.norm(axis))
    return _cylinder(radius, 0.0, length, segments).transformed(_rotation_y_to(axis), p0_arr)


def _hollow_profile(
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


def _star_polygon(rng: np.random.Generator, count: int, r_min: float, r_max: float) -> np.ndarray:
    """(count, 2) polygon star-shaped about the origin: jittered angles, random radii."""
    theta = 2.0 * np.pi * (np.arange(count) + rng.uniform(-0.35, 0.35, count)) / count
    radius = rng.uniform(r_min, r_max, count)
    return np.stack([radius * np.cos(theta), radius * np.sin(theta)], 1)


def _legs(half_x: float, half_z: float, top: float, width: float, round_legs: bool) -> list[Mesh]:
    """Four legs from the floor to ``top`` at the corners (+-half_x, +-half_z)."""
    legs = []
    for sx in (-1.0, 1.0):
        for sz in (-1.0, 1.0):
            x, z = sx * half_x, sz * half_z
            if round_legs:
                legs.append(_cylinder(width / 2, 0.0, top, 12).transformed(translation=(x, 0, z)))
            else:
                legs.append(_box((x, top / 2, z), (width, top, width)))
    return legs


# --------------------------------------------------------------------------------------------
# Families
# --------------------------------------------------------------------------------------------


def _random_primitive(rng: np.random.Generator, size: float) -> Mesh:
    """One primitive of random kind and proportions, roughly centred on the origin."""
    kind = rng.integers(6)
    aspect = rng.uniform(0.4, 1.0, 3)
    if kind == 0:
        return _box((0, 0, 0), size * aspect)
    if kind == 1:
        h = size * aspect[0]
        return _cylinder(size * aspect[1] / 2, -h / 2, h / 2)
    if kind == 2:
        h = size * aspect[0]
        return _cone(size * aspect[1] / 2, h).transformed(translation=(0, -h / 3, 0))
    if kind == 3:
        return _sphere(size / 2).transformed(scale=aspect)
    if kind == 4:
        major = size * 0.35
        return _torus(major, major * rng.uniform(0.15, 0.45))
    return _capsule(size * aspect[1] / 4, size * aspect[0] / 3)


def _primitive_union(rng: np.random.Generator) -> Mesh:
    parts = []
    for i in range(rng.integers(3, 7)):
        offset = np.zeros(3) if i == 0 else rng.normal(0.0, 0.3, 3)
        part = _random_primitive(rng, rng.uniform(0.35, 1.0))
        parts.append(part.transformed(_random_rotation(rng), offset))
    return Mesh.concat(parts)


def _box_stack(rng: np.random.Generator) -> Mesh:
    parts, y, centre = [], 0.0, np.zeros(2)
    for _ in range(rng.integers(3, 7)):
        size = np.array([rng.uniform(0.3, 1.2), rng.uniform(0.1, 0.5), rng.uniform(0.3, 1.2)])
        centre = centre + rng.uniform(-0.2, 0.2, 2)
        box = _box((0, size[1] / 2, 0), size)
        parts.append(
            box.transformed(_rotation('y', rng.uniform(-0.4, 0.4)), (centre[0], y, centre[1]))
        )
        y += size[1]
    return Mesh.concat(parts)


def _table(rng: np.random.Generator) -> Mesh:
    height, thick = rng.uniform(0.5, 1.1), rng.uniform(0.03, 0.08)
    parts = []
    if rng.random() < 0.3:
        radius = rng.uniform(0.4, 0.8)
        parts.append(_cylinder(radius, height - thick, height, 40))
        # Feet or legs, never a round base: round tables must not be surfaces of revolution.
        count, phase = int(rng.integers(3, 5)), rng.uniform(0.0, 2.0 * np.pi)
        angles = phase + 2.0 * np.pi * np.arange(count) / count
        if rng.random() < 0.5:
            parts.append(_cylinder(rng.uniform(0.03, 0.07), 0.0, height - thick, 16))
            foot = radius * rng.uniform(0.4, 0.7)
            for angle in angles:
                tip = (foot * np.cos(angle), 0.02, foot * np.sin(angle))
                parts.append(_cylinder_between((0.0, 0.02, 0.0), tip, 0.025, 10))
        else:
            inset = radius * rng.uniform(0.55, 0.8)
            width = rng.uniform(0.03, 0.07)
            for angle in angles:
                leg = _cylinder(width / 2, 0.0, height - thick, 12)
                parts.append(
                    leg.transformed(
                        translation=(inset * np.cos(angle), 0.0, inset * np.sin(angle))
                    )
                )
        return Mesh.concat(parts)
    half_x, half_z = rng.uniform(0.4, 1.0), rng.uniform(0.25, 0.6)
    parts.append(_box((0, height - thick / 2, 0), (2 * half_x, thick, 2 * half_z)))
    leg = rng.uniform(0.03, 0.08)
    inset = rng.uniform(0.0, 0.1)
    lx, lz = half_x - leg / 2 - inset, half_z - leg / 2 - inset
    parts += _legs(lx, lz, height - thick, leg, rng.random() < 0.4)
    if rng.random() < 0.5:
        apron = rng.uniform(0.05, 0.12)
        y = height - thick - apron / 2
        parts.append(_box((0, y, lz), (2 * lx, apron, 0.02)))
        parts.append(_box((0, y, -lz), (2 * lx, apron, 0.02)))
        parts.append(_box((lx, y, 0), (0.02, apron, 2 * lz)))
        parts.append(_box((-lx, y, 0), (0.02, apron, 2 * lz)))
    if rng.random() < 0.3:
        shelf_y = rng.uniform(0.1, 0.3) * height
        parts.append(_box((0, shelf_y, 0), (2 * lx, thick * 0.7, 2 * lz)))
    return Mesh.concat(parts)


def _chair(rng: np.random.Generator) -> Mesh:
    width, depth = rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.6)
    seat_y, seat_t = rng.uniform(0.4, 0.5), rng.uniform(0.04, 0.08)
    leg = rng.uniform(0.03, 0.05)
    parts = [_box((0, seat_y - seat_t / 2, 0), (width, seat_t, depth))]
    parts += _legs(width / 2 - leg, depth / 2 - leg, seat_y - seat_t, leg, rng.random() < 0.4)
    back_h = rng.uniform(0.3, 0.6)
    back_z = -depth / 2 + 0.02
    if rng.random() < 0.5:
        back = _box((0, back_h / 2, 0), (width, back_h, 0.03))
        parts.append(
            back.transformed(_rotation('x', -rng.uniform(0.0, 0.25)), (0, seat_y, back_z))
        )
    else:
        for sx in (-1.0, 1.0):
            parts.append(
                _box((sx * (width / 2 - leg / 2), seat_y + back_h / 2, back_z), (leg, back_h, leg))
            )
        slats = rng.integers(1, 4)
        for k in range(slats):
            y = seat_y + back_h * (1.0 - (k + 0.5) * 0.6 / slats) - 0.04
            parts.append(_box((0, y, back_z), (width - leg, rng.uniform(0.03, 0.1), 0.02)))
    if rng.random() < 0.3:
        arm_y = seat_y + rng.uniform(0.18, 0.28)
        for sx in (-1.0, 1.0):
            x = sx * (width / 2 - 0.02)
            parts.append(_box((x, arm_y, 0), (0.04, 0.03, depth)))
            parts.append(
                _box((x, (arm_y + seat_y) / 2, depth / 2 - 0.04), (0.03, arm_y - seat_y, 0.03))
            )
    return Mesh.concat(parts)


def _shelf(rng: np.random.Generator) -> Mesh:
    width, height, depth = rng.uniform(0.6, 1.2), rng.uniform(0.8, 2.0), rng.uniform(0.25, 0.45)
    t = rng.uniform(0.02, 0.04)
    parts = [
        _box((-width / 2 + t / 2, height / 2, 0), (t, height, depth)),
        _box((width / 2 - t / 2, height / 2, 0), (t, height, depth)),
        _box((0, height - t / 2, 0), (width, t, depth)),
    ]
    plinth = rng.uniform(0.0, 0.1)
    parts.append(_box((0, plinth + t / 2, 0), (width - 2 * t, t, depth)))
    if plinth > 0.02:
        parts.append(_box((0, plinth / 2, depth / 2 - t), (width - 2 * t, plinth, t)))
    shelves = rng.integers(2, 7)
    for k in range(1, shelves):
        y = plinth + (height - plinth) * k / shelves
        parts.append(_box((0, y, 0), (width - 2 * t, t, depth - t)))
    if rng.random() < 0.6:
        parts.append(_box((0, height / 2, -depth / 2 + t / 4), (width, height, t / 2)))
    return Mesh.concat(parts)


def _bed(rng: np.random.Generator) -> Mesh:
    length, width = rng.uniform(1.9, 2.2), rng.uniform(0.9, 1.8)
    frame_lo, frame_h = rng.uniform(0.0, 0.15), rng.uniform(0.15, 0.3)
    mattress = rng.uniform(0.15, 0.25)
    parts = [_box((0, frame_lo + frame_h / 2, 0), (width, frame_h, length))]
    if frame_lo > 0.03:
        parts += _legs(width / 2 - 0.05, length / 2 - 0.05, frame_lo, 0.06, False)
    top = frame_lo + frame_h
    parts.append(_box((0, top + mattress / 2, 0.02), (width - 0.06, mattress, length - 0.08)))
    head_h = rng.uniform(0.5, 1.1)
    parts.append(_box((0, head_h / 2, -length / 2 - 0.03), (width + 0.04, head_h, 0.06)))
    if rng.random() < 0.5:
        foot_h = rng.uniform(top + 0.05, head_h)
        parts.append(_box((0, foot_h / 2, length / 2 + 0.03), (width + 0.04, foot_h, 0.06)))
    pillows = 1 if width < 1.3 else 2
    for k in range(pillows):
        x = 0.0 if pillows == 1 else (k - 0.5) * width / 2
        pillow = _sphere(0.5).transformed(scale=(min(0.6, width / pillows - 0.1), 0.12, 0.35))
        parts.append(
            pillow.transformed(translation=(x, top + mattress + 0.05, -length / 2 + 0.25))
        )
    return Mesh.concat(parts)


def _sofa(rng: np.random.Generator) -> Mesh:
    width, depth = rng.uniform(1.4, 2.4), rng.uniform(0.8, 1.0)
    seat_y, base_lo = rng.uniform(0.35, 0.45), rng.uniform(0.0, 0.1)
    back_t, back_h = rng.uniform(0.15, 0.25), rng.uniform(0.3, 0.5)
    arm_w, arm_h = rng.uniform(0.1, 0.25), rng.uniform(0.1, 0.3)
    cushion = 0.1
    parts = [
        _box((0, (base_lo + seat_y - cushion) / 2, 0), (width, seat_y - cushion - base_lo, depth))
    ]
    if base_lo > 0.02:
        parts += _legs(width / 2 - 0.08, depth / 2 - 0.08, base_lo, 0.05, rng.random() < 0.5)
    parts.append(
        _box(
            (0, (base_lo + seat_y + back_h) / 2, -depth / 2 + back_t / 2),
            (width, seat_y + back_h - base_lo, back_t),
        )
    )
    for sx in (-1.0, 1.0):
        parts.append(
            _box(
                (sx * (width / 2 - arm_w / 2), (base_lo + seat_y + arm_h) / 2, 0),
                (arm_w, seat_y + arm_h - base_lo, depth),
            )
        )
    cushions = rng.integers(1, 4)
    inner = width - 2 * arm_w
    for k in range(cushions):
        x = -inner / 2 + inner * (k + 0.5) / cushions
        parts.append(
            _box(
                (x, seat_y - cushion / 2, back_t / 2),
                (inner / cushions - 0.02, cushion, depth - back_t),
            )
        )
    return Mesh.concat(parts)


def _desk(rng: np.random.Generator) -> Mesh:
    width, depth, height = rng.uniform(1.0, 1.6), rng.uniform(0.5, 0.8), rng.uniform(0.7, 0.78)
    t = rng.uniform(0.025, 0.05)
    parts = [_box((0, height - t / 2, 0), (width, t, depth))]
    pedestal_w = rng.uniform(0.35, 0.45)
    sides = (-1.0, 1.0) if rng.random() < 0.4 else (rng.choice([-1.0, 1.0]),)
    for side in sides:
        x = side * (width / 2 - pedestal_w / 2)
        parts.append(_box((x, (height - t) / 2, 0), (pedestal_w, height - t, depth - 0.04)))
        drawers = rng.integers(2, 5)
        for k in range(drawers):
            y = (height - t) * (k + 0.5) / drawers
            parts.append(
                _box(
                    (x, y, depth / 2 - 0.01),
                    (pedestal_w - 0.04, (height - t) / drawers - 0.02, 0.02),
                )
            )
    if len(sides) == 1:
        x = -sides[0] * (width / 2 - 0.03)
        if rng.random() < 0.5:
            parts.append(_box((x, (height - t) / 2, 0), (0.04, height - t, depth - 0.04)))
        else:
            for z in (-1.0, 1.0):
                parts.append(
                    _box((x, (height - t) / 2, z * (depth / 2 - 0.03)), (0.04, height - t, 0.04))
                )
    if rng.random() < 0.5:
        parts.append(_box((0, height * 0.6, -depth / 2 + 0.03), (width - 0.1, height * 0.4, 0.02)))
    return Mesh.concat(parts)


def _lamp(rng: np.random.Generator) -> Mesh:
    base_r, base_h = rng.uniform(0.12, 0.25), rng.uniform(0.02, 0.06)
    pole_r, pole_h = rng.uniform(0.01, 0.025), rng.uniform(0.8, 1.6)
    shade_r0, shade_h = rng.uniform(0.15, 0.3), rng.uniform(0.15, 0.35)
    shade_r1 = shade_r0 * rng.uniform(0.4, 0.9)
    wall = 0.012
    parts = []
    if rng.random() < 0.5:
        parts.append(_cylinder(base_r, 0.0, base_h, 32))
    else:
        parts.append(_frustum(base_r, base_r * 0.4, 0.0, base_h * 2, 32))
    parts.append(_cylinder(pole_r, 0.0, pole_h, 12))
    y0 = pole_h - shade_h * rng.uniform(0.3, 0.7)
    y1 = y0 + shade_h
    parts.append(
        _revolve(
            [(shade_r0 - wall, y0), (shade_r0, y0), (shade_r1, y1), (shade_r1 - wall, y1)],
            40,
            closed=True,
        )
    )
    parts.append(_sphere(rng.uniform(0.03, 0.05)).transformed(translation=(0, pole_h, 0)))
    return Mesh.concat(parts)


def _vase(rng: np.random.Generator) -> Mesh:
    height, base_r = rng.uniform(0.6, 1.5), rng.uniform(0.15, 0.3)
    t = np.linspace(0.0, 1.0, 24)
    shape = np.ones_like(t)
    for k in range(1, 4):
        shape += rng.uniform(-0.3, 0.3) / k * np.sin(k * np.pi * t + rng.uniform(0, 2 * np.pi))
    radii = base_r * np.clip(shape, 0.25, None)
    return _revolve(_hollow_profile(t * height, radii, 0.015, 0.03), 40)


def _bottle(rng: np.random.Generator) -> Mesh:
    body_r, body_h = rng.uniform(0.15, 0.3), rng.uniform(0.4, 0.8)
    shoulder_h = rng.uniform(0.1, 0.25)
    neck_r, neck_h = body_r * rng.uniform(0.2, 0.4), rng.uniform(0.1, 0.3)
    lip = rng.uniform(0.005, 0.02)
    s = np.linspace(0.0, 1.0, 8)[1:]
    shoulder = np.stack(
        [neck_r + (body_r - neck_r) * (1 + np.cos(np.pi * s)) / 2, body_h + shoulder_h * s], 1
    )
    top = body_h + shoulder_h + neck_h
    profile = np.concatenate(
        [
            [(0.0, 0.0), (body_r * 0.93, 0.0), (body_r, 0.03)],
            [(body_r, body_h)],
            shoulder,
            [(neck_r, top - 0.03), (neck_r + lip, top - 0.03), (neck_r + lip, top), (0.0, top)],
        ]
    )
    return _revolve(profile, 40)


def _bowl(rng: np.random.Generator) -> Mesh:
    rim_r, height = rng.uniform(0.4, 0.8), rng.uniform(0.15, 0.45)
    foot_r, foot_h = rim_r * rng.uniform(0.3, 0.5), rng.uniform(0.0, 0.04)
    wall = rng.uniform(0.02, 0.04)
    t = np.linspace(0.0, 1.0, 16)
    radii = foot_r + (rim_r - foot_r) * np.sin(np.pi / 2 * t) ** rng.uniform(0.5, 1.0)
    heights = foot_h + (height - foot_h) * t
    profile = _hollow_profile(
        np.concatenate([[0.0], heights]), np.concatenate([[foot_r], radii]), wall, foot_h + wall
    )
    return _revolve(profile, 48)


def _cup(rng: np.random.Generator) -> Mesh:
    r0, height = rng.uniform(0.25, 0.4), rng.uniform(0.6, 1.1)
    r1 = r0 * rng.uniform(1.0, 1.4)
    heights = np.array([0.0, 0.02, height])
    radii = np.array([r0 * 0.95, r0, r1])
    return _revolve(
        _hollow_profile(heights, radii, rng.uniform(0.02, 0.05), rng.uniform(0.04, 0.08)), 40
    )


def _goblet(rng: np.random.Generator) -> Mesh:
    foot_r, foot_t = rng.uniform(0.2, 0.35), rng.uniform(0.02, 0.04)
    stem_r, stem_h = rng.uniform(0.02, 0.05), rng.uniform(0.2, 0.5)
    bowl_r, bowl_h = rng.uniform(0.2, 0.4), rng.uniform(0.3, 0.5)
    wall, bottom = 0.012, rng.uniform(0.02, 0.05)
    t = np.linspace(0.0, 1.0, 14)[1:]
    bowl_radii = stem_r + (bowl_r - stem_r) * np.sin(np.pi / 2 * t) ** rng.uniform(0.4, 0.9)
    y_stem = foot_t + stem_h
    heights = np.concatenate([[0.0, foot_t, foot_t + 0.02, y_stem], y_stem + bowl_h * t])
    radii = np.concatenate([[foot_r, foot_r, stem_r, stem_r], bowl_radii])
    # The inner wall stops at the bowl's bottom: the stem stays solid.
    return _revolve(_hollow_profile(heights, radii, wall, y_stem + bottom), 40)


def _extrusion(rng: np.random.Generator) -> Mesh:
    polygon = _star_polygon(rng, int(rng.integers(5, 13)), 0.4, 1.0)
    depth = rng.uniform(0.15, 1.5)
    return _extrude(polygon, -depth / 2, depth / 2, str(rng.choice(['x', 'y', 'z'])), (0.0, 0.0))


def _gear(rng: np.random.Generator) -> Mesh:
    teeth = int(rng.integers(5, 10))
    root = rng.uniform(0.6, 0.8)
    tips = root + rng.uniform(0.15, 0.3) * rng.uniform(0.85, 1.15, teeth)
    pitch = 2.0 * np.pi / teeth
    fractions = np.array([0.0, 0.15, 0.45, 0.6])
    points = []
    for k in range(teeth):
        width = rng.uniform(0.85, 1.15)
        angles = k * pitch + pitch * np.minimum(fractions * width, 0.95)
        radii = np.array([root, tips[k], tips[k], root])
        points.append(np.stack([radii * np.cos(angles), radii * np.sin(angles)], 1))
    thick = rng.uniform(0.1, 0.3)
    hub_r, hub_l = rng.uniform(0.15, 0.3), thick + rng.uniform(0.1, 0.4)
    arm_l = rng.uniform(0.9, 1.4)
    parts = [
        _extrude(np.concatenate(points), -thick / 2, thick / 2, 'z', (0.0, 0.0)),
        _cylinder_between((0, 0, -hub_l / 2), (0, 0, hub_l / 2), hub_r, 24),
        # The crank arm and knob break the gear's discrete rotational symmetry.
        _box((arm_l / 2, 0, thick / 2 + 0.05), (arm_l, 0.15, 0.1)),
        _cylinder_between(
            (arm_l - 0.05, 0, thick / 2), (arm_l - 0.05, 0, thick / 2 + 0.35), 0.06, 16
        ),
    ]
    return Mesh.concat(parts)


def _l_bracket(rng: np.random.Generator) -> Mesh:
    a, b, t = rng.uniform(0.5, 1.2), rng.uniform(0.5, 1.2), rng.uniform(0.06, 0.2)
    width = rng.uniform(0.2, 1.0)
    outline = [(0, 0), (a, 0), (a, t), (t, t), (t, b), (0, b)]
    parts = [_extrude(outline, 0.0, width, 'z', (t / 2, t / 2))]
    if rng.random() < 0.5:
        g, gt = rng.uniform(0.3, 0.8) * min(a, b), min(0.05, width / 3)
        parts.append(
            _extrude([(t, t), (t + g, t), (t, t + g)], width / 2 - gt / 2, width / 2 + gt / 2, 'z')
        )
    return Mesh.concat(parts)


def _stairs(rng: np.random.Generator) -> Mesh:
    steps = int(rng.integers(3, 9))
    tread, riser, width = rng.uniform(0.2, 0.35), rng.uniform(0.12, 0.22), rng.uniform(0.6, 1.5)
    run = steps * tread
    outline = [(0.0, 0.0), (run, 0.0), (run, steps * riser)]
    for k in range(steps - 1, 0, -1):
        outline += [(k * tread, (k + 1) * riser), (k * tread, k * riser)]
    outline.append((0.0, riser))
    # Every point of a staircase is visible from low in its tallest column.
    parts = [_extrude(outline, -width / 2, width / 2, 'z', (run - tread / 2, riser / 2))]
    if rng.random() < 0.5:
        z = rng.choice([-1.0, 1.0]) * (width / 2 - 0.03)
        rail = rng.uniform(0.6, 0.9)
        tops = []
        for k in range(0, steps, 2):
            x, y = (k + 0.5) * tread, (k + 1) * riser
            parts.append(_cylinder(0.015, y, y + rail, 10).transformed(translation=(x, 0, z)))
            tops.append((x, y + rail, z))
        if len(tops) > 1:
            parts.append(_cylinder_between(tops[0], tops[-1], 0.025, 12))
    return Mesh.concat(parts)


def _signed_power(values: np.ndarray, exponent: float) -> np.ndarray:
    return np.sign(values) * np.abs(values) ** exponent


def _superquadric(rng: np.random.Generator) -> Mesh:
    # Unequal horizontal axes: a == c would make a surface of revolution when e2 = 1.
    a, b = rng.uniform(0.5, 1.0), rng.uniform(0.4, 1.0)
    c = a * rng.uniform(0.4, 0.8)
    if rng.random() < 0.5:
        a, c = c, a
    e1, e2 = rng.uniform(0.25, 1.8, 2)
    eta = np.linspace(-np.pi / 2, np.pi / 2, 22)[1:-1, None]
    omega = 2.0 * np.pi * np.arange(40)[None] / 40
    ring_r = _signed_power(np.cos(eta), e1)
    rings = np.stack(
        [
            a * ring_r * _signed_power(np.cos(omega), e2),
            np.broadcast_to(b * _signed_power(np.sin(eta), e1), (20, 40)),
            -c * ring_r * _signed_power(np.sin(omega), e2),
        ],
        -1,
    )
    return _tube(rings, start=(0.0, -b, 0.0), end=(0.0, b, 0.0))


def _blob(rng: np.random.Generator) -> Mesh:
    eta = np.linspace(-np.pi / 2, np.pi / 2, 24)[1:-1, None]
    omega = 2.0 * np.pi * np.arange(44)[None] / 44
    directions = np.stack(
        [
            np.cos(eta) * np.cos(omega),
            np.broadcast_to(np.sin(eta), (22, 44)),
            -np.cos(eta) * np.sin(omega),
        ],
        -1,
    )
    poles = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    # exp of a random cubic polynomial on the sphere: harmonics up to degree 3.
    exponents = [
        (i, j, k) for i in range(4) for j in range(4) for k in range(4) if 1 <= i + j + k <= 3
    ]
    coeffs = [rng.normal(0.0, 0.45 / (i + j + k)) for i, j, k in exponents]

    def radius(d: np.ndarray) -> np.ndarray:
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        log_r = sum(w * x**i * y**j * z**k for w, (i, j, k) in zip(coeffs, exponents))
        return np.exp(log_r)[..., None]

    rings = directions * radius(directions)
    ends = poles * radius(poles)
    mesh = _tube(rings, start=ends[0], end=ends[1])
    return mesh.transformed(scale=rng.uniform(0.7, 1.2, 3))


def _plate(rng: np.random.Generator) -> Mesh:
    outline = _star_polygon(rng, int(rng.integers(4, 9)), 0.55, 1.0)  # (x, z)
    thick = rng.uniform(0.02, 0.05)
    parts = [_extrude(outline[:, ::-1], 0.0, thick, 'y', (0.0, 0.0))]
    for _ in range(rng.integers(1, 5)):
        r, phi = rng.uniform(0.0, 0.55), rng.uniform(0, 2 * np.pi)
        boss = _cylinder(rng.uniform(0.05, 0.12), thick, thick + rng.uniform(0.05, 0.2), 16)
        parts.append(boss.transformed(translation=(r * np.cos(phi), 0, r * np.sin(phi))))
    if rng.random() < 0.5:
        k = rng.integers(len(outline))
        p, q = outline[k], outline[(k + 1) % len(outline)]
        edge = q - p
        height = rng.uniform(0.1, 0.3)
        flange = _box((0, height / 2, 0), (np.linalg.norm(edge), height, thick))
        mid = (p + q) / 2 * 0.97
        yaw = np.arctan2(-edge[1], edge[0])
        parts.append(flange.transformed(_rotation('y', yaw), (mid[0], thick, mid[1])))
    return Mesh.concat(parts)


def _curved_shell(rng: np.random.Generator) -> Mesh:
    radius, thick, height = rng.uniform(0.5, 1.0), rng.uniform(0.02, 0.05), rng.uniform(0.2, 1.5)
    angle = np.deg2rad(rng.uniform(60.0, 240.0))
    loop = [(radius, 0.0), (radius + thick, 0.0), (radius + thick, height), (radius, height)]
    return _sweep_arc(loop, angle, int(np.ceil(np.rad2deg(angle) / 5.0)))


def _pipe(rng: np.random.Generator) -> Mesh:
    bend, tube = rng.uniform(0.3, 0.8), rng.uniform(0.06, 0.15)
    angle = np.deg2rad(rng.uniform(45.0, 180.0))
    phi = 2.0 * np.pi * np.arange(14) / 14
    loop = np.stack([bend + tube * np.cos(phi), tube * np.sin(phi)], 1)
    parts = [_sweep_arc(loop, angle, int(np.ceil(np.rad2deg(angle) / 7.5)))]
    start = np.array([bend, 0.0, 0.0])
    end = np.array([bend * np.cos(angle), 0.0, -bend * np.sin(angle)])
    tangent = np.array([-np.sin(angle), 0.0, -np.cos(angle)])
    tip0 = start + np.array([0.0, 0.0, rng.uniform(0.2, 1.0)])
    tip1 = end + tangent * rng.uniform(0.2, 1.0)
    parts.append(_cylinder_between(tip0, start, tube, 14))
    parts.append(_cylinder_between(end, tip1, tube, 14))
    if rng.random() < 0.6:
        flange_r, flange_t = tube * rng.uniform(1.4, 2.0), rng.uniform(0.03, 0.06)
        for tip, inward in ((tip0, start - tip0), (tip1, end - tip1)):
            inward = inward / np.linalg.norm(inward)
            parts.append(_cylinder_between(tip, tip + flange_t * inward, flange_r, 20))
    if rng.random() < 0.3:
        branch = tip0 + (start - tip0) * rng.uniform(0.3, 0.7)
        parts.append(
            _cylinder_between(branch, branch + (0, rng.uniform(0.2, 0.5), 0), tube * 0.7, 12)
        )
    return Mesh.concat(parts)


def _airplane(rng: np.random.Generator) -> Mesh:
    length, radius = rng.uniform(1.5, 2.5), rng.uniform(0.08, 0.15)
    nose, tail = rng.uniform(0.1, 0.2) * length, rng.uniform(0.2, 0.3) * length
    s = np.linspace(0.0, 1.0, 7)[1:]
    profile = np.concatenate(
        [
            [(0.0, 0.0)],
            np.stack([radius * np.sqrt(s), nose * s], 1),
            [(radius, length - tail)],
            np.stack([radius * (1 - 0.7 * s), length - tail + tail * s], 1),
            [(0.0, length)],
        ]
    )
    parts = [_revolve(profile, 24).transformed(_rotation('z', -np.pi / 2))]
    span, root, tip = rng.uniform(1.2, 2.4), rng.uniform(0.25, 0.45), rng.uniform(0.08, 0.2)
    sweep, wing_x = rng.uniform(0.0, 0.4), rng.uniform(0.3, 0.45) * length
    wing_y, wing_t = rng.uniform(-0.6, 0.6) * radius, rng.uniform(0.02, 0.04)

    def planform(
        x0: float, half_span: float, chord0: float, chord1: float, back: float
    ) -> list[tuple[float, float]]:
        xz = [
            (x0, 0.0),
            (x0 + back, half_span),
            (x0 + back + chord1, half_span),
            (x0 + chord0, 0.0),
            (x0 + back + chord1, -half_span),
            (x0 + back, -half_span),
        ]
        return [(z, x) for x, z in xz]

    parts.append(
        _extrude(
            planform(wing_x, span / 2, root, tip, sweep),
            wing_y - wing_t / 2,
            wing_y + wing_t / 2,
            'y',
            (0.0, wing_x + root / 2),
        )
    )
    stab_x = length - rng.uniform(0.12, 0.2) * length
    stab_root = root * rng.uniform(0.4, 0.6)
    parts.append(
        _extrude(
            planform(
                stab_x, span * rng.uniform(0.2, 0.35), stab_root, stab_root * 0.5, stab_root * 0.4
            ),
            -0.01,
            0.01,
            'y',
            (0.0, stab_x + stab_root / 2),
        )
    )
    fin_h = rng.uniform(0.2, 0.45)
    fin = [
        (stab_x, 0.0),
        (stab_x + stab_root * 1.2, 0.0),
        (stab_x + stab_root * 1.3, fin_h),
        (stab_x + stab_root * 0.8, fin_h),
    ]
    parts.append(_extrude(fin, -0.012, 0.012, 'z'))
    engines = int(rng.choice([0, 1, 2]))
    for k in range(engines):
        z = span / 2 * (0.35 + 0.3 * k)
        for sz in (-1.0, 1.0):
            x0 = wing_x + sweep * (0.35 + 0.3 * k) - 0.05
            y0 = wing_y - 0.07
            parts.append(
                _cylinder_between((x0 - 0.1, y0, sz * z), (x0 + 0.25, y0, sz * z), 0.05, 16)
            )
    return Mesh.concat(parts)


def _car(rng: np.random.Generator) -> Mesh:
    length, width = rng.uniform(3.5, 4.8), rng.uniform(1.6, 2.0)
    clearance, body_h = rng.uniform(0.15, 0.25), rng.uniform(0.5, 0.8)
    cabin_h = rng.uniform(0.4, 0.6)
    rear, front = -rng.uniform(0.2, 0.35) * length, rng.uniform(0.1, 0.25) * length
    top = clearance + body_h
    side = [
        (-length / 2, clearance),
        (length / 2, clearance),
        (length / 2, top - 0.1),
        (length / 2 - 0.3, top),
        (front, top),
        (front - rng.uniform(0.3, 0.6), top + cabin_h),
        (rear + rng.uniform(0.1, 0.4), top + cabin_h),
        (rear, top),
        (-length / 2, top),
    ]
    parts = [_extrude(side, -width / 2, width / 2, 'z', (0.0, clearance + body_h / 2))]
    wheel_r, axle = rng.uniform(0.3, 0.4), length / 2 - rng.uniform(0.6, 0.8)
    for x in (-axle, axle):
        for sz in (-1.0, 1.0):
            z0 = sz * (width / 2 - 0.2)
            parts.append(
                _cylinder_between((x, wheel_r, z0), (x, wheel_r, z0 + sz * 0.25), wheel_r, 24)
            )
    if rng.random() < 0.3:
        parts.append(_box((-length / 2 + 0.15, top + 0.15, 0), (0.25, 0.04, width * 0.9)))
    return Mesh.concat(parts)


def _monitor(rng: np.random.Generator) -> Mesh:
    width, height, depth = rng.uniform(0.5, 0.9), rng.uniform(0.3, 0.55), rng.uniform(0.02, 0.05)
    lift = rng.uniform(0.1, 0.3)
    centre_y = lift + height / 2
    parts = [_box((0, centre_y, 0), (width, height, depth))]
    if rng.random() < 0.5:
        parts.append(_box((0, centre_y, -depth / 2 - 0.03), (width * 0.6, height * 0.6, 0.06)))
    neck = rng.uniform(0.03, 0.08)
    parts.append(_box((0, centre_y / 2 + 0.01, -depth / 2 - 0.06), (neck, centre_y, 0.03)))
    if rng.random() < 0.5:
        parts.append(
            _box(
                (0, 0.01, -depth / 2 - 0.06),
                (width * rng.uniform(0.3, 0.5), 0.02, rng.uniform(0.15, 0.25)),
            )
        )
    else:
        parts.append(
            _cylinder(rng.uniform(0.1, 0.15), 0.0, 0.02, 32).transformed(
                translation=(0, 0, -depth / 2 - 0.06)
            )
        )
    return Mesh.concat(parts)


def _house(rng: np.random.Generator) -> Mesh:
    width, depth, walls = rng.uniform(1.0, 2.0), rng.uniform(0.8, 1.5), rng.uniform(0.6, 1.2)
    ridge, overhang = rng.uniform(0.3, 0.8), rng.uniform(0.0, 0.1)
    parts = [_box((0, walls / 2, 0), (width, walls, depth))]
    if rng.random() < 0.7:
        # Gable roof: a triangle in (y, z) extruded along x.
        triangle = [
            (walls, -depth / 2 - overhang),
            (walls, depth / 2 + overhang),
            (walls + ridge, 0.0),
        ]
        parts.append(_extrude(triangle, -width / 2 - overhang, width / 2 + overhang, 'x'))
    else:
        # Hip roof: a four-sided pyramid.
        pyramid = _cone(np.sqrt(0.5), ridge, 4).transformed(_rotation('y', np.pi / 4))
        parts.append(
            pyramid.transformed(
                scale=(width + 2 * overhang, 1.0, depth + 2 * overhang)
            ).transformed(translation=(0, walls, 0))
        )
    if rng.random() < 0.6:
        x = rng.uniform(-0.3, 0.3) * width
        parts.append(
            _box(
                (x, walls + ridge * 0.7, rng.uniform(-0.2, 0.2) * depth), (0.12, ridge * 1.0, 0.12)
            )
        )
    if rng.random() < 0.5:
        parts.append(
            _box((rng.uniform(-0.3, 0.3) * width, 0.2, depth / 2 + 0.01), (0.2, 0.4, 0.02))
        )
    return Mesh.concat(parts)


@dataclass(frozen=True)
class Family:
    """A procedural shape family: a category of the generated dataset.

    Attributes:
        name: category name written to ``shape_names.txt``.
        kind: what builds it (union, furniture, revolution, extrusion, surface, thin, tube,
            vehicle, building).
        symmetric: a surface of revolution (excluded from AO, as ModelNet40's symmetric classes).
        build: ``rng -> Mesh`` before normalisation.
    """

    name: str
    kind: str
    symmetric: bool
    build: Callable[[np.random.Generator], Mesh]


FAMILIES: tuple[Family, ...] = (
    Family('primitive_union', 'union', False, _primitive_union),
    Family('box_stack', 'union', False, _box_stack),
    Family('table', 'furniture', False, _table),
    Family('chair', 'furniture', False, _chair),
    Family('shelf', 'furniture', False, _shelf),
    Family('bed', 'furniture', False, _bed),
    Family('sofa', 'furniture', False, _sofa),
    Family('desk', 'furniture', False, _desk),
    Family('lamp', 'revolution', True, _lamp),
    Family('vase', 'revolution', True, _vase),
    Family('bottle', 'revolution', True, _bottle),
    Family('bowl', 'revolution', True, _bowl),
    Family('cup', 'revolution', True, _cup),
    Family('goblet', 'revolution', True, _goblet),
    Family('extrusion', 'extrusion', False, _extrusion),
    Family('gear', 'extrusion', False, _gear),
    Family('l_bracket', 'extrusion', False, _l_bracket),
    Family('stairs', 'extrusion', False, _stairs),
    Family('superquadric', 'surface', False, _superquadric),
    Family('blob', 'surface', False, _blob),
    Family('plate', 'thin', False, _plate),
    Family('curved_shell', 'thin', False, _curved_shell),
    Family('pipe', 'tube', False, _pipe),
    Family('airplane', 'vehicle', False, _airplane),
    Family('car', 'vehicle', False, _car),
    Family('monitor', 'furniture', False, _monitor),
    Family('house', 'building', False, _house),
)

HELD_OUT_FAMILIES = ('sofa', 'goblet', 'gear', 'stairs', 'blob', 'pipe', 'car')
"""Unseen categories (7 of 27, one of each kind but union): only in the test partition."""


def family_names() -> list[str]:
    """Names of all families, in label order."""
    return [family.name for family in FAMILIES]


def _family(name: str) -> Family:
    for family in FAMILIES:
        if family.name == name:
            return family
    raise InputError(f'unknown shape family {name!r}; known: {family_names()}')


def _rng(seed: int | np.random.Generator) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def build_mesh(family: str, seed: int | np.random.Generator) -> Mesh:
    """The (unnormalised) mesh of one shape of ``family``; a seed always gives the same mesh."""
    return _family(family).build(_rng(seed))


# --------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------


def sample_surface(
    mesh: Mesh, num_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface samples with their (outward) face normals.

    Args:
        mesh: the mesh.
        num_points: samples to draw.
        rng: random generator.

    Returns:
        points (num_points, 3) float64 and unit normals (num_points, 3) float64.
    """
    corners = mesh.vertices[mesh.faces]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    cumulative = np.cumsum(double_area)
    if not cumulative[-1] > 0.0:
        raise InputError('mesh has no surface area')
    face = np.searchsorted(cumulative, rng.random(num_points) * cumulative[-1], side='right')
    face = np.minimum(face, len(cumulative) - 1)  # zero-area faces are never drawn
    root, v = np.sqrt(rng.random((num_points, 1))), rng.random((num_points, 1))
    a, b, c = corners[face, 0], corners[face, 1], corners[face, 2]
    points = (1.0 - root) * a + root * (1.0 - v) * b + root * v * c
    normals = cross[face] / double_area[face, None]
    return points, normals


def normalise_points(points: np.ndarray) -> np.ndarray:
    """Centre (N, 3) points on their mean and scale them so the farthest lies at radius 1."""
    centred = points - points.mean(axis=0)
    return centred / np.linalg.norm(centred, axis=1).max()


def generate_shape(
    family: str, seed: int | np.random.Generator, num_points: int = NUM_POINTS
) -> tuple[np.ndarray, np.ndarray]:
    """One normalised shape: points in the unit sphere and their unit normals.

    Args:
        family: a name from :func:`family_names`.
        seed: integer seed or generator; the same seed gives the same points.
        num_points: surface samples.

    Returns:
        points (num_points, 3) float32, max radius 1, centred on their mean; normals
        (num_points, 3) float32, unit, outward.
    """
    rng = _rng(seed)
    mesh = _family(family).build(rng)
    points, normals = sample_surface(mesh, num_points, rng)
    return normalise_points(points).astype(np.float32), normals.astype(np.float32)


# --------------------------------------------------------------------------------------------
# Dataset
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DatasetSummary:
    """What :func:`generate_dataset` wrote.

    Attributes:
        root: the dataset folder.
        train_shapes: shapes in the train partition.
        test_shapes: shapes in the test partition.
        families: number of families (categories).
        seconds: wall time of the generation (s).
    """

    root: Path
    train_shapes: int
    test_shapes: int
    families: int
    seconds: float


def _shape_seed(seed: int, partition: str, family: str, index: int) -> np.random.Generator:
    """Generator of one shape: stable under adding families or changing counts."""
    entropy = [seed, _PARTITION_CODES[partition], zlib.crc32(family.encode()), index]
    return np.random.default_rng(entropy)


def _generate_partition(
    partition: str, count: int, seed: int, bar: tqdm
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    names = family_names()
    families = [f for f in FAMILIES if partition == 'test' or f.name not in HELD_OUT_FAMILIES]
    total = count * len(families)
    points = np.empty((total, NUM_POINTS, 3), dtype=np.float32)
    normals = np.empty((total, NUM_POINTS, 3), dtype=np.float32)
    labels = np.empty(total, dtype=np.int64)
    row = 0
    for family in families:
        for index in range(count):
            rng = _shape_seed(seed, partition, family.name, index)
            points[row], normals[row] = generate_shape(family.name, rng)
            labels[row] = names.index(family.name)
            row += 1
            bar.update(1)
    # ModelNet40's shards mix categories.
    order = np.random.default_rng([seed, _PARTITION_CODES[partition]]).permutation(total)
    return points[order], normals[order], labels[order]


def generate_dataset(
    root: str | Path,
    train_per_family: int = DEFAULT_TRAIN_PER_FAMILY,
    test_per_family: int = DEFAULT_TEST_PER_FAMILY,
    seed: int = 0,
    progress: bool = False,
) -> DatasetSummary:
    """Generate both partitions into ``root`` in the ModelNet40 HDF5 layout.

    Held-out families get ``test_per_family`` test shapes and no training shapes. Besides the
    layout, ``symmetric_names.txt``, ``held_out_names.txt`` and ``procedural.json`` (the
    generator's parameters) are written.

    Args:
        root: dataset folder (created if missing).
        train_per_family: training shapes per non-held-out family (>= 1).
        test_per_family: test shapes per family (>= 1).
        seed: dataset seed (>= 0).
        progress: show a tqdm progress bar on stderr.

    Raises:
        InputError: a count or the seed is out of range.
    """
    if train_per_family < 1 or test_per_family < 1:
        raise InputError(
            f'shapes per family must be >= 1, got train={train_per_family}, test={test_per_family}'
        )
    if seed < 0:
        raise InputError(f'seed must be >= 0, got {seed}')
    root = Path(root)
    names = family_names()
    train_families = len(FAMILIES) - len(HELD_OUT_FAMILIES)
    total = train_per_family * train_families + test_per_family * len(FAMILIES)
    start = time.perf_counter()
    with tqdm(total=total, disable=not progress, unit='shape', desc='shapes') as bar:
        train = _generate_partition('train', train_per_family, seed, bar)
        test = _generate_partition('test', test_per_family, seed, bar)
    write_split(root, 'train', *train, names)
    write_split(root, 'test', *test, names)
    symmetric = [f.name for f in FAMILIES if f.symmetric]
    (root / SYMMETRIC_NAMES_FILE).write_text(''.join(f'{n}\n' for n in symmetric))
    (root / HELD_OUT_NAMES_FILE).write_text(''.join(f'{n}\n' for n in HELD_OUT_FAMILIES))
    seconds = time.perf_counter() - start
    metadata = {
        'generator': __name__,
        'version': GENERATOR_VERSION,
        'seed': seed,
        'train_per_family': train_per_family,
        'test_per_family': test_per_family,
        'num_points': NUM_POINTS,
        'families': names,
        'held_out': list(HELD_OUT_FAMILIES),
        'symmetric': symmetric,
        'train_shapes': len(train[2]),
        'test_shapes': len(test[2]),
        'seconds': round(seconds, 2),
    }
    (root / METADATA_FILE).write_text(json.dumps(metadata, indent=2) + '\n')
    return DatasetSummary(root, len(train[2]), len(test[2]), len(FAMILIES), seconds)


def default_dataset_dir() -> Path:
    """``$ROPNET_DATA`` if set, else ``~/.cache/ropnet/procedural``."""
    override = os.environ.get('ROPNET_DATA')
    if override:
        return Path(override).expanduser()
    return Path.home() / '.cache' / 'ropnet' / 'procedural'


def _is_complete(root: Path) -> bool:
    required = (METADATA_FILE, SHAPE_NAMES_FILE, 'train_files.txt', 'test_files.txt')
    return all((root / name).is_file() for name in required)


def ensure_dataset(
    path: str | Path | None = None,
    train_per_family: int = DEFAULT_TRAIN_PER_FAMILY,
    test_per_family: int = DEFAULT_TEST_PER_FAMILY,
    seed: int = 0,
    progress: bool = False,
) -> Path:
    """The procedural dataset at ``path`` (default :func:`default_dataset_dir`), made if missing.

    An existing complete dataset is returned as it is, whatever parameters made it. A new one is
    generated into a temporary sibling folder and renamed into place, so an interrupted run
    never leaves a half-written dataset behind.

    Raises:
        DatasetError: ``path`` exists, is not empty and is not a complete dataset.
    """
    root = Path(path) if path is not None else default_dataset_dir()
    if _is_complete(root):
        return root
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise DatasetError(
            f'{root}: exists but is not a complete procedural dataset; remove it '
            'or regenerate it with ropnet-make-dataset --overwrite'
        )
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = root.parent / f'.{root.name}.tmp-{os.getpid()}'
    try:
        generate_dataset(staging, train_per_family, test_per_family, seed, progress)
        try:
            os.replace(staging, root)
        except OSError:
            if not _is_complete(root):  # not another process that finished first
                raise
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return root


_LAYOUT_PATTERNS = (
    'ply_data_train*.h5',
    'ply_data_test*.h5',
    'train_files.txt',
    'test_files.txt',
    SHAPE_NAMES_FILE,
    SYMMETRIC_NAMES_FILE,
    HELD_OUT_NAMES_FILE,
    METADATA_FILE,
)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be >= 1, got {value}')
    return value


def main(argv: Sequence[str] | None = None) -> int:
    """``ropnet-make-dataset``: generate the procedural dataset; returns the exit code."""
    parser = argparse.ArgumentParser(
        prog='ropnet-make-dataset',
        description='Generate procedural shapes in the ModelNet40 HDF5 layout.',
    )
    parser.add_argument(
        '--output',
        type=Path,
        default=None,
        help=f'dataset folder (default: {default_dataset_dir()})',
    )
    parser.add_argument(
        '--train-per-family',
        type=_positive_int,
        default=DEFAULT_TRAIN_PER_FAMILY,
        help='training shapes per family (held-out families get none)',
    )
    parser.add_argument(
        '--test-per-family',
        type=_positive_int,
        default=DEFAULT_TEST_PER_FAMILY,
        help='test shapes per family',
    )
    parser.add_argument('--seed', type=int, default=0, help='dataset seed (>= 0)')
    parser.add_argument(
        '--overwrite',
        action='store_true',
        help='replace the dataset files in a non-empty --output',
    )
    parser.add_argument('--no-progress', action='store_true', help='hide the progress bar')
    args = parser.parse_args(argv)
    output: Path = args.output if args.output is not None else default_dataset_dir()
    try:
        if output.exists() and not output.is_dir():
            raise DatasetError(f'{output}: exists and is not a folder')
        if output.exists() and any(output.iterdir()):
            if not args.overwrite:
                raise DatasetError(
                    f'{output}: folder is not empty (use --overwrite to replace the dataset in it)'
                )
            for pattern in _LAYOUT_PATTERNS:
                for stale in output.glob(pattern):
                    stale.unlink()
        summary = generate_dataset(
            output,
            args.train_per_family,
            args.test_per_family,
            args.seed,
            progress=not args.no_progress,
        )
    except (RopnetError, OSError) as err:
        print(f'ropnet-make-dataset: error: {err}', file=sys.stderr)
        return 2
    total = summary.train_shapes + summary.test_shapes
    print(
        f'wrote {summary.train_shapes} train + {summary.test_shapes} test shapes of '
        f'{summary.families} families to {summary.root} in {summary.seconds:.1f} s '
        f'({total / summary.seconds:.0f} shapes/s)'
    )
    return 0


if __name__ == '__main__':
    sys.exit(main())
