"""Assemblies of primitives: random unions, box stacks, airplanes, cars and houses.

Every builder maps a generator to an unnormalised :class:`Mesh`; the draws from ``rng`` are
part of the dataset (a seed always gives the same shape).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ropnet_core.data.shapes import primitives
from ropnet_core.data.shapes.primitives import Mesh

__all__ = ['airplane', 'box_stack', 'car', 'house', 'primitive_union']


def _random_primitive(rng: np.random.Generator, size: float) -> Mesh:
    """One primitive of random kind and proportions, roughly centred on the origin."""
    kind = rng.integers(6)
    aspect = rng.uniform(0.4, 1.0, 3)
    if kind == 0:
        return primitives.box((0, 0, 0), size * aspect)
    if kind == 1:
        h = size * aspect[0]
        return primitives.cylinder(size * aspect[1] / 2, -h / 2, h / 2)
    if kind == 2:
        h = size * aspect[0]
        return primitives.cone(size * aspect[1] / 2, h).transformed(translation=(0, -h / 3, 0))
    if kind == 3:
        return primitives.sphere(size / 2).transformed(scale=aspect)
    if kind == 4:
        major = size * 0.35
        return primitives.torus(major, major * rng.uniform(0.15, 0.45))
    return primitives.capsule(size * aspect[1] / 4, size * aspect[0] / 3)


def primitive_union(rng: np.random.Generator) -> Mesh:
    parts = []
    for i in range(rng.integers(3, 7)):
        offset = np.zeros(3) if i == 0 else rng.normal(0.0, 0.3, 3)
        part = _random_primitive(rng, rng.uniform(0.35, 1.0))
        parts.append(part.transformed(primitives.random_rotation(rng), offset))
    return Mesh.concat(parts)


def box_stack(rng: np.random.Generator) -> Mesh:
    parts, y, centre = [], 0.0, np.zeros(2)
    for _ in range(rng.integers(3, 7)):
        size = np.array([rng.uniform(0.3, 1.2), rng.uniform(0.1, 0.5), rng.uniform(0.3, 1.2)])
        centre = centre + rng.uniform(-0.2, 0.2, 2)
        box = primitives.box((0, size[1] / 2, 0), size)
        parts.append(
            box.transformed(
                primitives.rotation('y', rng.uniform(-0.4, 0.4)), (centre[0], y, centre[1])
            )
        )
        y += size[1]
    return Mesh.concat(parts)


class _Wing(NamedTuple):
    """Where the main wing sits: what the tail and the engines are placed from."""

    span: float
    root_chord: float
    sweep: float
    x: float
    """Leading edge of the wing root along the fuselage."""
    y: float
    """Height of the wing's mid-plane."""


def _planform(
    x0: float, half_span: float, chord0: float, chord1: float, back: float
) -> list[tuple[float, float]]:
    """(z, x) outline of a swept, tapered lifting surface, root leading edge at ``x0``."""
    xz = [
        (x0, 0.0),
        (x0 + back, half_span),
        (x0 + back + chord1, half_span),
        (x0 + chord0, 0.0),
        (x0 + back + chord1, -half_span),
        (x0 + back, -half_span),
    ]
    return [(z, x) for x, z in xz]


def _fuselage(rng: np.random.Generator) -> tuple[Mesh, float, float]:
    """Body of revolution along +x with a rounded nose and a tapered tail; its length, radius."""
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
    body = primitives.revolve(profile, 24).transformed(primitives.rotation('z', -np.pi / 2))
    return body, length, radius


def _main_wing(rng: np.random.Generator, length: float, radius: float) -> tuple[Mesh, _Wing]:
    span, root, tip = rng.uniform(1.2, 2.4), rng.uniform(0.25, 0.45), rng.uniform(0.08, 0.2)
    sweep, wing_x = rng.uniform(0.0, 0.4), rng.uniform(0.3, 0.45) * length
    wing_y, wing_t = rng.uniform(-0.6, 0.6) * radius, rng.uniform(0.02, 0.04)
    mesh = primitives.extrude(
        _planform(wing_x, span / 2, root, tip, sweep),
        wing_y - wing_t / 2,
        wing_y + wing_t / 2,
        'y',
        (0.0, wing_x + root / 2),
    )
    return mesh, _Wing(span, root, sweep, wing_x, wing_y)


def _tail(rng: np.random.Generator, length: float, wing: _Wing) -> list[Mesh]:
    """Horizontal stabiliser and vertical fin."""
    stab_x = length - rng.uniform(0.12, 0.2) * length
    stab_root = wing.root_chord * rng.uniform(0.4, 0.6)
    stabiliser = primitives.extrude(
        _planform(
            stab_x, wing.span * rng.uniform(0.2, 0.35), stab_root, stab_root * 0.5, stab_root * 0.4
        ),
        -0.01,
        0.01,
        'y',
        (0.0, stab_x + stab_root / 2),
    )
    fin_h = rng.uniform(0.2, 0.45)
    fin = [
        (stab_x, 0.0),
        (stab_x + stab_root * 1.2, 0.0),
        (stab_x + stab_root * 1.3, fin_h),
        (stab_x + stab_root * 0.8, fin_h),
    ]
    return [stabiliser, primitives.extrude(fin, -0.012, 0.012, 'z')]


def _engines(rng: np.random.Generator, wing: _Wing) -> list[Mesh]:
    """Zero, one or two pairs of engine pods under the wing."""
    pods = []
    for k in range(int(rng.choice([0, 1, 2]))):
        z = wing.span / 2 * (0.35 + 0.3 * k)
        for sz in (-1.0, 1.0):
            x0 = wing.x + wing.sweep * (0.35 + 0.3 * k) - 0.05
            y0 = wing.y - 0.07
            pods.append(
                primitives.cylinder_between(
                    (x0 - 0.1, y0, sz * z), (x0 + 0.25, y0, sz * z), 0.05, 16
                )
            )
    return pods


def airplane(rng: np.random.Generator) -> Mesh:
    fuselage, length, radius = _fuselage(rng)
    wing, placement = _main_wing(rng, length, radius)
    return Mesh.concat([fuselage, wing, *_tail(rng, length, placement), *_engines(rng, placement)])


def car(rng: np.random.Generator) -> Mesh:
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
    parts = [primitives.extrude(side, -width / 2, width / 2, 'z', (0.0, clearance + body_h / 2))]
    wheel_r, axle = rng.uniform(0.3, 0.4), length / 2 - rng.uniform(0.6, 0.8)
    for x in (-axle, axle):
        for sz in (-1.0, 1.0):
            z0 = sz * (width / 2 - 0.2)
            parts.append(
                primitives.cylinder_between(
                    (x, wheel_r, z0), (x, wheel_r, z0 + sz * 0.25), wheel_r, 24
                )
            )
    if rng.random() < 0.3:
        parts.append(
            primitives.box((-length / 2 + 0.15, top + 0.15, 0), (0.25, 0.04, width * 0.9))
        )
    return Mesh.concat(parts)


def house(rng: np.random.Generator) -> Mesh:
    width, depth, walls = rng.uniform(1.0, 2.0), rng.uniform(0.8, 1.5), rng.uniform(0.6, 1.2)
    ridge, overhang = rng.uniform(0.3, 0.8), rng.uniform(0.0, 0.1)
    parts = [primitives.box((0, walls / 2, 0), (width, walls, depth))]
    if rng.random() < 0.7:
        # Gable roof: a triangle in (y, z) extruded along x.
        triangle = [
            (walls, -depth / 2 - overhang),
            (walls, depth / 2 + overhang),
            (walls + ridge, 0.0),
        ]
        parts.append(
            primitives.extrude(triangle, -width / 2 - overhang, width / 2 + overhang, 'x')
        )
    else:
        # Hip roof: a four-sided pyramid.
        pyramid = primitives.cone(np.sqrt(0.5), ridge, 4).transformed(
            primitives.rotation('y', np.pi / 4)
        )
        parts.append(
            pyramid.transformed(
                scale=(width + 2 * overhang, 1.0, depth + 2 * overhang)
            ).transformed(translation=(0, walls, 0))
        )
    if rng.random() < 0.6:
        x = rng.uniform(-0.3, 0.3) * width
        parts.append(
            primitives.box(
                (x, walls + ridge * 0.7, rng.uniform(-0.2, 0.2) * depth), (0.12, ridge * 1.0, 0.12)
            )
        )
    if rng.random() < 0.5:
        parts.append(
            primitives.box(
                (rng.uniform(-0.3, 0.3) * width, 0.2, depth / 2 + 0.01), (0.2, 0.4, 0.02)
            )
        )
    return Mesh.concat(parts)
