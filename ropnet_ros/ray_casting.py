"""Ray casting into a :class:`Scene`: per ray, the distance to the nearest surface (ROS-free).

Occlusion follows from taking the nearest hit over all primitives. Each ``_hit_*`` function
returns (P, R) hit distances, inf where a ray misses.
"""

from __future__ import annotations

import math

import numpy as np

from ropnet_core.errors import InputError
from ropnet_ros.scene_primitives import Scene

__all__ = ['cast_rays']

_EPS = 1e-9
"""Smallest accepted ray parameter (m): hits at the origin itself are ignored."""
_RAY_CHUNK = 8192
"""Rays cast at once; bounds the (primitives, rays) temporaries to a few tens of MB."""


def _safe_reciprocal(values: np.ndarray) -> np.ndarray:
    """1 / values with exact zeros nudged (keeping the sign convention +0 -> +tiny)."""
    nudged = np.where(values >= 0, np.maximum(values, 1e-300), np.minimum(values, -1e-300))
    return 1.0 / nudged


def _hit_boxes(
    origin: np.ndarray, directions: np.ndarray, scene: Scene, keep: np.ndarray
) -> np.ndarray:
    rotations, centers, half = (
        scene.box_rotations[keep],
        scene.box_centers[keep],
        scene.box_half_extents[keep],
    )
    # Slab test in each box's own frame: o' = R^T (o - c), d' = R^T d.
    local_origin = np.einsum('pji,pj->pi', rotations, origin[None, :] - centers)
    local_dirs = np.einsum('rj,pji->pri', directions, rotations)
    inv = _safe_reciprocal(local_dirs)
    t_low = (-half[:, None, :] - local_origin[:, None, :]) * inv
    t_high = (half[:, None, :] - local_origin[:, None, :]) * inv
    t_enter = np.minimum(t_low, t_high).max(axis=-1)
    t_exit = np.maximum(t_low, t_high).min(axis=-1)
    t_hit = np.where(t_enter > _EPS, t_enter, t_exit)
    return np.where((t_exit >= t_enter) & (t_hit > _EPS), t_hit, np.inf)


def _smallest_positive_root(
    a: np.ndarray, b_half: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Both roots of ``a t^2 + 2 b_half t + c = 0`` (inf where there is none), nearer first."""
    disc = b_half * b_half - a * c
    ok = (disc >= 0) & (a > 1e-18)
    sqrt_disc = np.sqrt(np.where(ok, disc, 0.0))
    a_safe = np.where(ok, a, 1.0)
    near = np.where(ok, (-b_half - sqrt_disc) / a_safe, np.inf)
    far = np.where(ok, (-b_half + sqrt_disc) / a_safe, np.inf)
    return near, far


def _hit_spheres(
    origin: np.ndarray, directions: np.ndarray, scene: Scene, keep: np.ndarray
) -> np.ndarray:
    offset = origin[None, :] - scene.sphere_centers[keep]
    b_half = directions @ offset.T
    c = np.sum(offset * offset, axis=1) - scene.sphere_radii[keep] ** 2
    near, far = _smallest_positive_root(np.ones_like(b_half), b_half, c[None, :])
    t_hit = np.where(near > _EPS, near, np.where(far > _EPS, far, np.inf))
    return t_hit.T


def _hit_cylinders(
    origin: np.ndarray, directions: np.ndarray, scene: Scene, keep: np.ndarray
) -> np.ndarray:
    axes, radii, heights = (
        scene.cylinder_axes[keep],
        scene.cylinder_radii[keep],
        scene.cylinder_heights[keep],
    )
    offset = origin[None, :] - scene.cylinder_bases[keep]
    offset_axial = np.sum(offset * axes, axis=1)
    offset_perp = offset - offset_axial[:, None] * axes
    dir_axial = directions @ axes.T
    # (R, P, 3) perpendicular parts of the directions; the lateral surface is a quadric in t.
    dir_perp = directions[:, None, :] - dir_axial[:, :, None] * axes[None, :, :]
    a = np.sum(dir_perp * dir_perp, axis=-1)
    b_half = np.sum(dir_perp * offset_perp[None, :, :], axis=-1)
    c = np.sum(offset_perp * offset_perp, axis=1) - radii**2
    near, far = _smallest_positive_root(a, b_half, np.broadcast_to(c, a.shape))
    best = np.full(a.shape, np.inf)
    for t_side in (near, far):
        axial = offset_axial[None, :] + t_side * dir_axial
        ok = np.isfinite(t_side) & (t_side > _EPS) & (axial >= 0) & (axial <= heights[None, :])
        best = np.where(ok, np.minimum(best, t_side), best)
    inv_axial = _safe_reciprocal(dir_axial)
    for cap_height in (np.zeros_like(heights), heights):
        t_cap = (cap_height[None, :] - offset_axial[None, :]) * inv_axial
        radial = offset_perp[None, :, :] + t_cap[:, :, None] * dir_perp
        inside = np.sum(radial * radial, axis=-1) <= (radii**2)[None, :]
        ok = np.isfinite(t_cap) & (t_cap > _EPS) & inside
        best = np.where(ok, np.minimum(best, t_cap), best)
    return best.T


def _hit_planes(origin: np.ndarray, directions: np.ndarray, scene: Scene) -> np.ndarray:
    normals = scene.plane_normals
    numerator = np.sum(normals * (scene.plane_points - origin[None, :]), axis=1)
    t_hit = numerator[:, None] * _safe_reciprocal(normals @ directions.T)
    return np.where(np.isfinite(t_hit) & (t_hit > _EPS), t_hit, np.inf)


def cast_rays(
    scene: Scene, origin: np.ndarray, directions: np.ndarray, max_range_m: float = math.inf
) -> np.ndarray:
    """Distance from ``origin`` to the nearest surface along each ray.

    Args:
        scene: the primitives.
        origin: (3,) common origin of the rays in the world (m).
        directions: (R,3) unit directions in the world.
        max_range_m: primitives whose bounding sphere lies beyond this range are skipped; a hit
            farther than it may then be missed (callers drop such ranges anyway).

    Returns:
        (R,) float64 distances along the rays (m); ``inf`` where a ray hits nothing.

    Raises:
        InputError: wrong shapes or non-finite values.
    """
    origin = np.asarray(origin, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise InputError(f'cast_rays: origin must be a finite (3,) array, got {origin.shape}')
    if directions.ndim != 2 or directions.shape[1] != 3 or not np.all(np.isfinite(directions)):
        raise InputError(
            f'cast_rays: directions must be a finite (R, 3) array, got {directions.shape}'
        )

    def near(centers: np.ndarray, bounds: np.ndarray) -> np.ndarray:
        return np.linalg.norm(centers - origin[None, :], axis=1) - bounds <= max_range_m

    keep_boxes = near(scene.box_centers, scene.box_bounds)
    keep_spheres = near(scene.sphere_centers, scene.sphere_radii)
    keep_cylinders = near(scene.cylinder_centers, scene.cylinder_bounds)

    ranges = np.full(len(directions), np.inf)
    # Near-parallel rays give huge (finite or inf) parameters by design; they never win the min.
    with np.errstate(over='ignore', invalid='ignore'):
        for start in range(0, len(directions), _RAY_CHUNK):
            ranges[start : start + _RAY_CHUNK] = _nearest_hits(
                scene,
                origin,
                directions[start : start + _RAY_CHUNK],
                keep_boxes,
                keep_spheres,
                keep_cylinders,
            )
    return ranges


def _nearest_hits(
    scene: Scene,
    origin: np.ndarray,
    chunk: np.ndarray,
    keep_boxes: np.ndarray,
    keep_spheres: np.ndarray,
    keep_cylinders: np.ndarray,
) -> np.ndarray:
    """(R,) nearest hit distance (m) of the rays ``chunk`` (R,3) over the kept primitives."""
    best = np.full(len(chunk), np.inf)
    candidates = []
    if keep_boxes.any():
        candidates.append(_hit_boxes(origin, chunk, scene, keep_boxes))
    if keep_spheres.any():
        candidates.append(_hit_spheres(origin, chunk, scene, keep_spheres))
    if keep_cylinders.any():
        candidates.append(_hit_cylinders(origin, chunk, scene, keep_cylinders))
    if len(scene.plane_normals):
        candidates.append(_hit_planes(origin, chunk, scene))
    for hits in candidates:
        best = np.minimum(best, hits.min(axis=0))
    return best
