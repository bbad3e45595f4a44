"""Furniture-like assemblies of boxes and cylinders.

Every builder maps a generator to an unnormalised :class:`Mesh`; the draws from ``rng`` are
part of the dataset (a seed always gives the same shape).
"""

from __future__ import annotations

import numpy as np

from ropnet_core.data.shapes import primitives
from ropnet_core.data.shapes.primitives import Mesh

__all__ = ['bed', 'chair', 'desk', 'monitor', 'shelf', 'sofa', 'table']


def _legs(half_x: float, half_z: float, top: float, width: float, round_legs: bool) -> list[Mesh]:
    """Four legs from the floor to ``top`` at the corners (+-half_x, +-half_z)."""
    legs = []
    for sx in (-1.0, 1.0):
        for sz in (-1.0, 1.0):
            x, z = sx * half_x, sz * half_z
            if round_legs:
                legs.append(
                    primitives.cylinder(width / 2, 0.0, top, 12).transformed(translation=(x, 0, z))
                )
            else:
                legs.append(primitives.box((x, top / 2, z), (width, top, width)))
    return legs


def table(rng: np.random.Generator) -> Mesh:
    height, thick = rng.uniform(0.5, 1.1), rng.uniform(0.03, 0.08)
    parts = []
    if rng.random() < 0.3:
        radius = rng.uniform(0.4, 0.8)
        parts.append(primitives.cylinder(radius, height - thick, height, 40))
        # Feet or legs, never a round base: round tables must not be surfaces of revolution.
        count, phase = int(rng.integers(3, 5)), rng.uniform(0.0, 2.0 * np.pi)
        angles = phase + 2.0 * np.pi * np.arange(count) / count
        if rng.random() < 0.5:
            parts.append(primitives.cylinder(rng.uniform(0.03, 0.07), 0.0, height - thick, 16))
            foot = radius * rng.uniform(0.4, 0.7)
            for angle in angles:
                tip = (foot * np.cos(angle), 0.02, foot * np.sin(angle))
                parts.append(primitives.cylinder_between((0.0, 0.02, 0.0), tip, 0.025, 10))
        else:
            inset = radius * rng.uniform(0.55, 0.8)
            width = rng.uniform(0.03, 0.07)
            for angle in angles:
                leg = primitives.cylinder(width / 2, 0.0, height - thick, 12)
                parts.append(
                    leg.transformed(
                        translation=(inset * np.cos(angle), 0.0, inset * np.sin(angle))
                    )
                )
        return Mesh.concat(parts)
    half_x, half_z = rng.uniform(0.4, 1.0), rng.uniform(0.25, 0.6)
    parts.append(primitives.box((0, height - thick / 2, 0), (2 * half_x, thick, 2 * half_z)))
    leg = rng.uniform(0.03, 0.08)
    inset = rng.uniform(0.0, 0.1)
    lx, lz = half_x - leg / 2 - inset, half_z - leg / 2 - inset
    parts += _legs(lx, lz, height - thick, leg, rng.random() < 0.4)
    if rng.random() < 0.5:
        apron = rng.uniform(0.05, 0.12)
        y = height - thick - apron / 2
        parts.append(primitives.box((0, y, lz), (2 * lx, apron, 0.02)))
        parts.append(primitives.box((0, y, -lz), (2 * lx, apron, 0.02)))
        parts.append(primitives.box((lx, y, 0), (0.02, apron, 2 * lz)))
        parts.append(primitives.box((-lx, y, 0), (0.02, apron, 2 * lz)))
    if rng.random() < 0.3:
        shelf_y = rng.uniform(0.1, 0.3) * height
        parts.append(primitives.box((0, shelf_y, 0), (2 * lx, thick * 0.7, 2 * lz)))
    return Mesh.concat(parts)


def chair(rng: np.random.Generator) -> Mesh:
    width, depth = rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.6)
    seat_y, seat_t = rng.uniform(0.4, 0.5), rng.uniform(0.04, 0.08)
    leg = rng.uniform(0.03, 0.05)
    parts = [primitives.box((0, seat_y - seat_t / 2, 0), (width, seat_t, depth))]
    parts += _legs(width / 2 - leg, depth / 2 - leg, seat_y - seat_t, leg, rng.random() < 0.4)
    back_h = rng.uniform(0.3, 0.6)
    back_z = -depth / 2 + 0.02
    if rng.random() < 0.5:
        back = primitives.box((0, back_h / 2, 0), (width, back_h, 0.03))
        parts.append(
            back.transformed(
                primitives.rotation('x', -rng.uniform(0.0, 0.25)), (0, seat_y, back_z)
            )
        )
    else:
        for sx in (-1.0, 1.0):
            parts.append(
                primitives.box(
                    (sx * (width / 2 - leg / 2), seat_y + back_h / 2, back_z), (leg, back_h, leg)
                )
            )
        slats = rng.integers(1, 4)
        for k in range(slats):
            y = seat_y + back_h * (1.0 - (k + 0.5) * 0.6 / slats) - 0.04
            parts.append(
                primitives.box((0, y, back_z), (width - leg, rng.uniform(0.03, 0.1), 0.02))
            )
    if rng.random() < 0.3:
        arm_y = seat_y + rng.uniform(0.18, 0.28)
        for sx in (-1.0, 1.0):
            x = sx * (width / 2 - 0.02)
            parts.append(primitives.box((x, arm_y, 0), (0.04, 0.03, depth)))
            parts.append(
                primitives.box(
                    (x, (arm_y + seat_y) / 2, depth / 2 - 0.04), (0.03, arm_y - seat_y, 0.03)
                )
            )
    return Mesh.concat(parts)


def shelf(rng: np.random.Generator) -> Mesh:
    width, height, depth = rng.uniform(0.6, 1.2), rng.uniform(0.8, 2.0), rng.uniform(0.25, 0.45)
    t = rng.uniform(0.02, 0.04)
    parts = [
        primitives.box((-width / 2 + t / 2, height / 2, 0), (t, height, depth)),
        primitives.box((width / 2 - t / 2, height / 2, 0), (t, height, depth)),
        primitives.box((0, height - t / 2, 0), (width, t, depth)),
    ]
    plinth = rng.uniform(0.0, 0.1)
    parts.append(primitives.box((0, plinth + t / 2, 0), (width - 2 * t, t, depth)))
    if plinth > 0.02:
        parts.append(primitives.box((0, plinth / 2, depth / 2 - t), (width - 2 * t, plinth, t)))
    shelves = rng.integers(2, 7)
    for k in range(1, shelves):
        y = plinth + (height - plinth) * k / shelves
        parts.append(primitives.box((0, y, 0), (width - 2 * t, t, depth - t)))
    if rng.random() < 0.6:
        parts.append(primitives.box((0, height / 2, -depth / 2 + t / 4), (width, height, t / 2)))
    return Mesh.concat(parts)


def bed(rng: np.random.Generator) -> Mesh:
    length, width = rng.uniform(1.9, 2.2), rng.uniform(0.9, 1.8)
    frame_lo, frame_h = rng.uniform(0.0, 0.15), rng.uniform(0.15, 0.3)
    mattress = rng.uniform(0.15, 0.25)
    parts = [primitives.box((0, frame_lo + frame_h / 2, 0), (width, frame_h, length))]
    if frame_lo > 0.03:
        parts += _legs(width / 2 - 0.05, length / 2 - 0.05, frame_lo, 0.06, False)
    top = frame_lo + frame_h
    parts.append(
        primitives.box((0, top + mattress / 2, 0.02), (width - 0.06, mattress, length - 0.08))
    )
    head_h = rng.uniform(0.5, 1.1)
    parts.append(primitives.box((0, head_h / 2, -length / 2 - 0.03), (width + 0.04, head_h, 0.06)))
    if rng.random() < 0.5:
        foot_h = rng.uniform(top + 0.05, head_h)
        parts.append(
            primitives.box((0, foot_h / 2, length / 2 + 0.03), (width + 0.04, foot_h, 0.06))
        )
    pillows = 1 if width < 1.3 else 2
    for k in range(pillows):
        x = 0.0 if pillows == 1 else (k - 0.5) * width / 2
        pillow = primitives.sphere(0.5).transformed(
            scale=(min(0.6, width / pillows - 0.1), 0.12, 0.35)
        )
        parts.append(
            pillow.transformed(translation=(x, top + mattress + 0.05, -length / 2 + 0.25))
        )
    return Mesh.concat(parts)


def sofa(rng: np.random.Generator) -> Mesh:
    width, depth = rng.uniform(1.4, 2.4), rng.uniform(0.8, 1.0)
    seat_y, base_lo = rng.uniform(0.35, 0.45), rng.uniform(0.0, 0.1)
    back_t, back_h = rng.uniform(0.15, 0.25), rng.uniform(0.3, 0.5)
    arm_w, arm_h = rng.uniform(0.1, 0.25), rng.uniform(0.1, 0.3)
    cushion = 0.1
    parts = [
        primitives.box(
            (0, (base_lo + seat_y - cushion) / 2, 0), (width, seat_y - cushion - base_lo, depth)
        )
    ]
    if base_lo > 0.02:
        parts += _legs(width / 2 - 0.08, depth / 2 - 0.08, base_lo, 0.05, rng.random() < 0.5)
    parts.append(
        primitives.box(
            (0, (base_lo + seat_y + back_h) / 2, -depth / 2 + back_t / 2),
            (width, seat_y + back_h - base_lo, back_t),
        )
    )
    for sx in (-1.0, 1.0):
        parts.append(
            primitives.box(
                (sx * (width / 2 - arm_w / 2), (base_lo + seat_y + arm_h) / 2, 0),
                (arm_w, seat_y + arm_h - base_lo, depth),
            )
        )
    cushions = rng.integers(1, 4)
    inner = width - 2 * arm_w
    for k in range(cushions):
        x = -inner / 2 + inner * (k + 0.5) / cushions
        parts.append(
            primitives.box(
                (x, seat_y - cushion / 2, back_t / 2),
                (inner / cushions - 0.02, cushion, depth - back_t),
            )
        )
    return Mesh.concat(parts)


def desk(rng: np.random.Generator) -> Mesh:
    width, depth, height = rng.uniform(1.0, 1.6), rng.uniform(0.5, 0.8), rng.uniform(0.7, 0.78)
    t = rng.uniform(0.025, 0.05)
    parts = [primitives.box((0, height - t / 2, 0), (width, t, depth))]
    pedestal_w = rng.uniform(0.35, 0.45)
    sides = (-1.0, 1.0) if rng.random() < 0.4 else (rng.choice([-1.0, 1.0]),)
    for side in sides:
        x = side * (width / 2 - pedestal_w / 2)
        parts.append(
            primitives.box((x, (height - t) / 2, 0), (pedestal_w, height - t, depth - 0.04))
        )
        drawers = rng.integers(2, 5)
        for k in range(drawers):
            y = (height - t) * (k + 0.5) / drawers
            parts.append(
                primitives.box(
                    (x, y, depth / 2 - 0.01),
                    (pedestal_w - 0.04, (height - t) / drawers - 0.02, 0.02),
                )
            )
    if len(sides) == 1:
        x = -sides[0] * (width / 2 - 0.03)
        if rng.random() < 0.5:
            parts.append(
                primitives.box((x, (height - t) / 2, 0), (0.04, height - t, depth - 0.04))
            )
        else:
            for z in (-1.0, 1.0):
                parts.append(
                    primitives.box(
                        (x, (height - t) / 2, z * (depth / 2 - 0.03)), (0.04, height - t, 0.04)
                    )
                )
    if rng.random() < 0.5:
        parts.append(
            primitives.box((0, height * 0.6, -depth / 2 + 0.03), (width - 0.1, height * 0.4, 0.02))
        )
    return Mesh.concat(parts)


def monitor(rng: np.random.Generator) -> Mesh:
    width, height, depth = rng.uniform(0.5, 0.9), rng.uniform(0.3, 0.55), rng.uniform(0.02, 0.05)
    lift = rng.uniform(0.1, 0.3)
    centre_y = lift + height / 2
    parts = [primitives.box((0, centre_y, 0), (width, height, depth))]
    if rng.random() < 0.5:
        parts.append(
            primitives.box((0, centre_y, -depth / 2 - 0.03), (width * 0.6, height * 0.6, 0.06))
        )
    neck = rng.uniform(0.03, 0.08)
    parts.append(
        primitives.box((0, centre_y / 2 + 0.01, -depth / 2 - 0.06), (neck, centre_y, 0.03))
    )
    if rng.random() < 0.5:
        parts.append(
            primitives.box(
                (0, 0.01, -depth / 2 - 0.06),
                (width * rng.uniform(0.3, 0.5), 0.02, rng.uniform(0.15, 0.25)),
            )
        )
    else:
        parts.append(
            primitives.cylinder(rng.uniform(0.1, 0.15), 0.0, 0.02, 32).transformed(
                translation=(0, 0, -depth / 2 - 0.06)
            )
        )
    return Mesh.concat(parts)
