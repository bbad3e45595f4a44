"""Surfaces of revolution (the symmetric families).

Every builder maps a generator to an unnormalised :class:`Mesh`; the draws from ``rng`` are
part of the dataset (a seed always gives the same shape).
"""

from __future__ import annotations

import numpy as np

from ropnet_core.data.shapes import primitives
from ropnet_core.data.shapes.primitives import Mesh

__all__ = ['bottle', 'bowl', 'cup', 'goblet', 'lamp', 'vase']


def lamp(rng: np.random.Generator) -> Mesh:
    base_r, base_h = rng.uniform(0.12, 0.25), rng.uniform(0.02, 0.06)
    pole_r, pole_h = rng.uniform(0.01, 0.025), rng.uniform(0.8, 1.6)
    shade_r0, shade_h = rng.uniform(0.15, 0.3), rng.uniform(0.15, 0.35)
    shade_r1 = shade_r0 * rng.uniform(0.4, 0.9)
    wall = 0.012
    parts = []
    if rng.random() < 0.5:
        parts.append(primitives.cylinder(base_r, 0.0, base_h, 32))
    else:
        parts.append(primitives.frustum(base_r, base_r * 0.4, 0.0, base_h * 2, 32))
    parts.append(primitives.cylinder(pole_r, 0.0, pole_h, 12))
    y0 = pole_h - shade_h * rng.uniform(0.3, 0.7)
    y1 = y0 + shade_h
    parts.append(
        primitives.revolve(
            [(shade_r0 - wall, y0), (shade_r0, y0), (shade_r1, y1), (shade_r1 - wall, y1)],
            40,
            closed=True,
        )
    )
    parts.append(
        primitives.sphere(rng.uniform(0.03, 0.05)).transformed(translation=(0, pole_h, 0))
    )
    return Mesh.concat(parts)


def vase(rng: np.random.Generator) -> Mesh:
    height, base_r = rng.uniform(0.6, 1.5), rng.uniform(0.15, 0.3)
    t = np.linspace(0.0, 1.0, 24)
    shape = np.ones_like(t)
    for k in range(1, 4):
        shape += rng.uniform(-0.3, 0.3) / k * np.sin(k * np.pi * t + rng.uniform(0, 2 * np.pi))
    radii = base_r * np.clip(shape, 0.25, None)
    return primitives.revolve(primitives.hollow_profile(t * height, radii, 0.015, 0.03), 40)


def bottle(rng: np.random.Generator) -> Mesh:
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
    return primitives.revolve(profile, 40)


def bowl(rng: np.random.Generator) -> Mesh:
    rim_r, height = rng.uniform(0.4, 0.8), rng.uniform(0.15, 0.45)
    foot_r, foot_h = rim_r * rng.uniform(0.3, 0.5), rng.uniform(0.0, 0.04)
    wall = rng.uniform(0.02, 0.04)
    t = np.linspace(0.0, 1.0, 16)
    radii = foot_r + (rim_r - foot_r) * np.sin(np.pi / 2 * t) ** rng.uniform(0.5, 1.0)
    heights = foot_h + (height - foot_h) * t
    profile = primitives.hollow_profile(
        np.concatenate([[0.0], heights]), np.concatenate([[foot_r], radii]), wall, foot_h + wall
    )
    return primitives.revolve(profile, 48)


def cup(rng: np.random.Generator) -> Mesh:
    r0, height = rng.uniform(0.25, 0.4), rng.uniform(0.6, 1.1)
    r1 = r0 * rng.uniform(1.0, 1.4)
    heights = np.array([0.0, 0.02, height])
    radii = np.array([r0 * 0.95, r0, r1])
    return primitives.revolve(
        primitives.hollow_profile(
            heights, radii, rng.uniform(0.02, 0.05), rng.uniform(0.04, 0.08)
        ),
        40,
    )


def goblet(rng: np.random.Generator) -> Mesh:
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
    return primitives.revolve(primitives.hollow_profile(heights, radii, wall, y_stem + bottom), 40)
