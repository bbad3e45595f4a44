"""Procedural shape families: closed triangle meshes built with numpy, sampled into points.

Every shape is a closed, outward-oriented triangle mesh built with numpy from a few mesh
primitives (swept rings capped by fans), normalised into the unit sphere and sampled with 2048
area-weighted surface points carrying their face normals. Objects stand upright with +y up, like
ModelNet40's HDF5 files. A shape is a pure function of its family and seed.

Families cover unions of primitives, furniture-like assemblies, surfaces of revolution (tagged
symmetric, as ModelNet40's bottle, bowl, cup, lamp and vase are), extruded polygons,
superquadrics, smooth random blobs, thin plates and shells, stairs, brackets, pipes and vehicles.
About a quarter of them, of mixed kinds, are held out: they appear only in the test partition,
for the unseen-category protocol.

Modules: ``primitives`` (the mesh and its building blocks), one module per group of families
(``assemblies``, ``furniture``, ``revolution``, ``mechanical``, ``surfaces``) and ``families``
(the registry, surface sampling and :func:`generate_shape`).
"""

from __future__ import annotations

from ropnet_core.data.shapes.families import (
    FAMILIES,
    HELD_OUT_FAMILIES,
    NUM_POINTS,
    Family,
    build_mesh,
    family_by_name,
    family_names,
    generate_shape,
    normalise_points,
    sample_surface,
)
from ropnet_core.data.shapes.primitives import Mesh

__all__ = [
    'FAMILIES',
    'HELD_OUT_FAMILIES',
    'NUM_POINTS',
    'Family',
    'Mesh',
    'build_mesh',
    'family_by_name',
    'family_names',
    'generate_shape',
    'normalise_points',
    'sample_surface',
]
