"""The procedural shape families, and one normalised, sampled shape of a family."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ropnet_core.data.shapes import assemblies, furniture, mechanical, revolution, surfaces
from ropnet_core.data.shapes.primitives import Mesh
from ropnet_core.errors import InputError

__all__ = [
    'FAMILIES',
    'HELD_OUT_FAMILIES',
    'NUM_POINTS',
    'Family',
    'build_mesh',
    'family_by_name',
    'family_names',
    'generate_shape',
    'normalise_points',
    'sample_surface',
]

NUM_POINTS = 2048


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
    Family('primitive_union', 'union', False, assemblies.primitive_union),
    Family('box_stack', 'union', False, assemblies.box_stack),
    Family('table', 'furniture', False, furniture.table),
    Family('chair', 'furniture', False, furniture.chair),
    Family('shelf', 'furniture', False, furniture.shelf),
    Family('bed', 'furniture', False, furniture.bed),
    Family('sofa', 'furniture', False, furniture.sofa),
    Family('desk', 'furniture', False, furniture.desk),
    Family('lamp', 'revolution', True, revolution.lamp),
    Family('vase', 'revolution', True, revolution.vase),
    Family('bottle', 'revolution', True, revolution.bottle),
    Family('bowl', 'revolution', True, revolution.bowl),
    Family('cup', 'revolution', True, revolution.cup),
    Family('goblet', 'revolution', True, revolution.goblet),
    Family('extrusion', 'extrusion', False, mechanical.extrusion),
    Family('gear', 'extrusion', False, mechanical.gear),
    Family('l_bracket', 'extrusion', False, mechanical.l_bracket),
    Family('stairs', 'extrusion', False, mechanical.stairs),
    Family('superquadric', 'surface', False, surfaces.superquadric),
    Family('blob', 'surface', False, surfaces.blob),
    Family('plate', 'thin', False, surfaces.plate),
    Family('curved_shell', 'thin', False, surfaces.curved_shell),
    Family('pipe', 'tube', False, mechanical.pipe),
    Family('airplane', 'vehicle', False, assemblies.airplane),
    Family('car', 'vehicle', False, assemblies.car),
    Family('monitor', 'furniture', False, furniture.monitor),
    Family('house', 'building', False, assemblies.house),
)

HELD_OUT_FAMILIES = ('sofa', 'goblet', 'gear', 'stairs', 'blob', 'pipe', 'car')
"""Unseen categories (7 of 27, one of each kind but union): only in the test partition."""


def family_names() -> list[str]:
    """Names of all families, in label order."""
    return [family.name for family in FAMILIES]


def family_by_name(name: str) -> Family:
    """The family called ``name``; InputError if there is none."""
    for family in FAMILIES:
        if family.name == name:
            return family
    raise InputError(f'unknown shape family {name!r}; known: {family_names()}')


def _rng(seed: int | np.random.Generator) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def build_mesh(family: str, seed: int | np.random.Generator) -> Mesh:
    """The (unnormalised) mesh of one shape of ``family``; a seed always gives the same mesh."""
    return family_by_name(family).build(_rng(seed))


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
    mesh = family_by_name(family).build(rng)
    points, normals = sample_surface(mesh, num_points, rng)
    return normalise_points(points).astype(np.float32), normals.astype(np.float32)
