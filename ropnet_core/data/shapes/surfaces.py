"""Superquadrics, smooth random blobs and thin plates and shells.

Every builder maps a generator to an unnormalised :class:`Mesh`; the draws from ``rng`` are
part of the dataset (a seed always gives the same shape).
"""

from __future__ import annotations

import numpy as np

from ropnet_core.data.shapes import primitives
from ropnet_core.data.shapes.primitives import Mesh

__all__ = ['blob', 'curved_shell', 'plate', 'superquadric']


def _signed_power(values: np.ndarray, exponent: float) -> np.ndarray:
    return np.sign(values) * np.abs(values) ** exponent


def superquadric(rng: np.random.Generator) -> Mesh:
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
    return primitives.tube(rings, start=(0.0, -b, 0.0), end=(0.0, b, 0.0))


def blob(rng: np.random.Generator) -> Mesh:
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
    mesh = primitives.tube(rings, start=ends[0], end=ends[1])
    return mesh.transformed(scale=rng.uniform(0.7, 1.2, 3))


def plate(rng: np.random.Generator) -> Mesh:
    outline = primitives.star_polygon(rng, int(rng.integers(4, 9)), 0.55, 1.0)  # (x, z)
    thick = rng.uniform(0.02, 0.05)
    parts = [primitives.extrude(outline[:, ::-1], 0.0, thick, 'y', (0.0, 0.0))]
    for _ in range(rng.integers(1, 5)):
        r, phi = rng.uniform(0.0, 0.55), rng.uniform(0, 2 * np.pi)
        boss = primitives.cylinder(
            rng.uniform(0.05, 0.12), thick, thick + rng.uniform(0.05, 0.2), 16
        )
        parts.append(boss.transformed(translation=(r * np.cos(phi), 0, r * np.sin(phi))))
    if rng.random() < 0.5:
        k = rng.integers(len(outline))
        p, q = outline[k], outline[(k + 1) % len(outline)]
        edge = q - p
        height = rng.uniform(0.1, 0.3)
        flange = primitives.box((0, height / 2, 0), (np.linalg.norm(edge), height, thick))
        mid = (p + q) / 2 * 0.97
        yaw = np.arctan2(-edge[1], edge[0])
        parts.append(flange.transformed(primitives.rotation('y', yaw), (mid[0], thick, mid[1])))
    return Mesh.concat(parts)


def curved_shell(rng: np.random.Generator) -> Mesh:
    radius, thick, height = rng.uniform(0.5, 1.0), rng.uniform(0.02, 0.05), rng.uniform(0.2, 1.5)
    angle = np.deg2rad(rng.uniform(60.0, 240.0))
    loop = [(radius, 0.0), (radius + thick, 0.0), (radius + thick, height), (radius, height)]
    return primitives.sweep_arc(loop, angle, int(np.ceil(np.rad2deg(angle) / 5.0)))
