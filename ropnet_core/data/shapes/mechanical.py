"""Extruded polygons, gears, brackets, stairs and bent pipes.

Every builder maps a generator to an unnormalised :class:`Mesh`; the draws from ``rng`` are
part of the dataset (a seed always gives the same shape).
"""

from __future__ import annotations

import numpy as np

from ropnet_core.data.shapes import primitives
from ropnet_core.data.shapes.primitives import Mesh

__all__ = ['extrusion', 'gear', 'l_bracket', 'pipe', 'stairs']


def extrusion(rng: np.random.Generator) -> Mesh:
    polygon = primitives.star_polygon(rng, int(rng.integers(5, 13)), 0.4, 1.0)
    depth = rng.uniform(0.15, 1.5)
    return primitives.extrude(
        polygon, -depth / 2, depth / 2, str(rng.choice(['x', 'y', 'z'])), (0.0, 0.0)
    )


def gear(rng: np.random.Generator) -> Mesh:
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
        primitives.extrude(np.concatenate(points), -thick / 2, thick / 2, 'z', (0.0, 0.0)),
        primitives.cylinder_between((0, 0, -hub_l / 2), (0, 0, hub_l / 2), hub_r, 24),
        # The crank arm and knob break the gear's discrete rotational symmetry.
        primitives.box((arm_l / 2, 0, thick / 2 + 0.05), (arm_l, 0.15, 0.1)),
        primitives.cylinder_between(
            (arm_l - 0.05, 0, thick / 2), (arm_l - 0.05, 0, thick / 2 + 0.35), 0.06, 16
        ),
    ]
    return Mesh.concat(parts)


def l_bracket(rng: np.random.Generator) -> Mesh:
    a, b, t = rng.uniform(0.5, 1.2), rng.uniform(0.5, 1.2), rng.uniform(0.06, 0.2)
    width = rng.uniform(0.2, 1.0)
    outline = [(0, 0), (a, 0), (a, t), (t, t), (t, b), (0, b)]
    parts = [primitives.extrude(outline, 0.0, width, 'z', (t / 2, t / 2))]
    if rng.random() < 0.5:
        g, gt = rng.uniform(0.3, 0.8) * min(a, b), min(0.05, width / 3)
        parts.append(
            primitives.extrude(
                [(t, t), (t + g, t), (t, t + g)], width / 2 - gt / 2, width / 2 + gt / 2, 'z'
            )
        )
    return Mesh.concat(parts)


def stairs(rng: np.random.Generator) -> Mesh:
    steps = int(rng.integers(3, 9))
    tread, riser, width = rng.uniform(0.2, 0.35), rng.uniform(0.12, 0.22), rng.uniform(0.6, 1.5)
    run = steps * tread
    outline = [(0.0, 0.0), (run, 0.0), (run, steps * riser)]
    for k in range(steps - 1, 0, -1):
        outline += [(k * tread, (k + 1) * riser), (k * tread, k * riser)]
    outline.append((0.0, riser))
    # Every point of a staircase is visible from low in its tallest column.
    parts = [primitives.extrude(outline, -width / 2, width / 2, 'z', (run - tread / 2, riser / 2))]
    if rng.random() < 0.5:
        z = rng.choice([-1.0, 1.0]) * (width / 2 - 0.03)
        rail = rng.uniform(0.6, 0.9)
        tops = []
        for k in range(0, steps, 2):
            x, y = (k + 0.5) * tread, (k + 1) * riser
            parts.append(
                primitives.cylinder(0.015, y, y + rail, 10).transformed(translation=(x, 0, z))
            )
            tops.append((x, y + rail, z))
        if len(tops) > 1:
            parts.append(primitives.cylinder_between(tops[0], tops[-1], 0.025, 12))
    return Mesh.concat(parts)


def pipe(rng: np.random.Generator) -> Mesh:
    bend, tube = rng.uniform(0.3, 0.8), rng.uniform(0.06, 0.15)
    angle = np.deg2rad(rng.uniform(45.0, 180.0))
    phi = 2.0 * np.pi * np.arange(14) / 14
    loop = np.stack([bend + tube * np.cos(phi), tube * np.sin(phi)], 1)
    parts = [primitives.sweep_arc(loop, angle, int(np.ceil(np.rad2deg(angle) / 7.5)))]
    start = np.array([bend, 0.0, 0.0])
    end = np.array([bend * np.cos(angle), 0.0, -bend * np.sin(angle)])
    tangent = np.array([-np.sin(angle), 0.0, -np.cos(angle)])
    tip0 = start + np.array([0.0, 0.0, rng.uniform(0.2, 1.0)])
    tip1 = end + tangent * rng.uniform(0.2, 1.0)
    parts.append(primitives.cylinder_between(tip0, start, tube, 14))
    parts.append(primitives.cylinder_between(end, tip1, tube, 14))
    if rng.random() < 0.6:
        flange_r, flange_t = tube * rng.uniform(1.4, 2.0), rng.uniform(0.03, 0.06)
        for tip, inward in ((tip0, start - tip0), (tip1, end - tip1)):
            inward = inward / np.linalg.norm(inward)
            parts.append(primitives.cylinder_between(tip, tip + flange_t * inward, flange_r, 20))
    if rng.random() < 0.3:
        branch = tip0 + (start - tip0) * rng.uniform(0.3, 0.7)
        parts.append(
            primitives.cylinder_between(
                branch, branch + (0, rng.uniform(0.2, 0.5), 0), tube * 0.7, 12
            )
        )
    return Mesh.concat(parts)
