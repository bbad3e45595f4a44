"""How each cloud of a pair is made partial: a random-plane crop or what a camera sees.

Steps 2-3 of the pair protocol (:mod:`ropnet_core.data.pair_protocol`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from ropnet_core.config import PairConfig
from ropnet_core.errors import InputError

__all__ = [
    'crop_count',
    'hidden_point_removal',
    'random_direction',
    'sample_and_crop',
    'sample_views',
    'visible_points',
]

_VIEW_ATTEMPTS = 8


def crop_count(config: PairConfig) -> int:
    """Points kept by the crop: ``ceil(keep_ratio * num_points)`` (717 for the paper)."""
    return math.ceil(config.keep_ratio * config.num_points - 1e-9)


def random_direction(rng: np.random.Generator) -> np.ndarray:
    """(3,) unit vector, uniform on the sphere."""
    while True:
        direction = rng.normal(size=3)
        norm = np.linalg.norm(direction)
        if norm > 1e-8:
            return direction / norm


def sample_and_crop(
    points: np.ndarray, normals: np.ndarray, config: PairConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Random subset of ``num_points``, then the part in front of a random plane (random order)."""
    subset = rng.choice(points.shape[0], size=config.num_points, replace=False)
    projection = points[subset] @ random_direction(rng)
    keep = crop_count(config)
    kept = np.sort(np.argpartition(-projection, keep - 1)[:keep])  # keeps the random order
    chosen = subset[kept]
    return points[chosen], normals[chosen]


def hidden_point_removal(
    points: np.ndarray, viewpoint: np.ndarray, radius_factor: float = 100.0
) -> np.ndarray:
    """The points visible from ``viewpoint``: Katz, Tal and Basri's hidden-point removal (2007).

    With the camera at the origin, every point is flipped through a sphere of radius R
    (``p -> p + 2 (R - |p|) p / |p|``); a point is visible when its image is a vertex of the
    convex hull of the images and the camera. ``R = radius_factor * max |p|``: a larger radius
    marks more points visible (fewer missed on a sparse cloud, more seen through near the
    silhouette). On the procedural shapes (2048 points, cameras at 2-3 radii) 100 keeps a median
    of about 830 points, 18 % of them with normals facing away; 10 keeps about 600 (7 %).

    Args:
        points: (N, 3) points, N >= 4, none at the viewpoint.
        viewpoint: (3,) camera position.
        radius_factor: R as a multiple of the farthest point's distance (> 1).

    Returns:
        (V,) int64 indices of the visible points, ascending.

    Raises:
        InputError: bad shapes, a point at the viewpoint, or points the hull cannot handle
            (fewer than 4, all in one plane).
    """
    points = np.asarray(points, dtype=np.float64)
    viewpoint = np.asarray(viewpoint, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 4:
        raise InputError(f'points must be (N >= 4, 3), got {points.shape}')
    if viewpoint.shape != (3,):
        raise InputError(f'viewpoint must be (3,), got {viewpoint.shape}')
    if not radius_factor > 1.0:
        raise InputError(f'radius_factor must be > 1, got {radius_factor}')
    relative = points - viewpoint
    distance = np.linalg.norm(relative, axis=1)
    if not distance.min() > 0.0:
        raise InputError('a point lies at the viewpoint')
    radius = radius_factor * distance.max()
    flipped = relative * (2.0 * radius / distance - 1.0)[:, None]
    try:
        hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    except QhullError as err:
        raise InputError(f'hidden-point removal: no convex hull of the points: {err}') from err
    vertices = hull.vertices
    return np.sort(vertices[vertices < points.shape[0]]).astype(np.int64)


def visible_points(
    points: np.ndarray,
    normals: np.ndarray | None,
    viewpoint: np.ndarray,
    radius_factor: float = 100.0,
) -> np.ndarray:
    """What a camera at ``viewpoint`` sees: :func:`hidden_point_removal`, then, with normals,
    back-face culling (points whose normal faces away from the camera are dropped).

    Hidden-point removal alone keeps some points of surfaces seen from behind near the
    silhouette (more for larger radii); a depth sensor does not see them.

    Args:
        points: (N, 3) points.
        normals: (N, 3) outward unit normals, or None (no culling).
        viewpoint: (3,) camera position.
        radius_factor: the spherical flip's radius, see :func:`hidden_point_removal`.

    Returns:
        (V,) int64 indices of the visible points, ascending.
    """
    visible = hidden_point_removal(points, viewpoint, radius_factor)
    if normals is None:
        return visible
    towards_camera = np.asarray(viewpoint, dtype=np.float64) - points[visible]
    facing = (towards_camera * np.asarray(normals, dtype=np.float64)[visible]).sum(axis=1) > 0.0
    return visible[facing]


def _view_direction_pair(
    rng: np.random.Generator, config: PairConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Two unit camera directions an angle U[view_angle_min_deg, view_angle_max_deg] apart."""
    first = random_direction(rng)
    while True:
        axis = np.cross(first, random_direction(rng))
        norm = np.linalg.norm(axis)
        if norm > 1e-6:
            break
    axis /= norm
    angle = np.radians(rng.uniform(config.view_angle_min_deg, config.view_angle_max_deg))
    second = np.cos(angle) * first + np.sin(angle) * np.cross(axis, first)
    return first, second


def sample_views(
    points: np.ndarray, normals: np.ndarray, config: PairConfig, rng: np.random.Generator
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Source and target as two cameras see the shape, ``crop_count(config)`` points each.

    Cameras look at the shape's centroid from ``U[view_distance_min, view_distance_max]``
    radii away; each cloud is a random subset (random order) of the points visible from its
    camera. A pair of viewpoints where either camera sees fewer points than needed is drawn
    again, up to ``_VIEW_ATTEMPTS`` times; after that the best pair seen is kept and the
    missing points are drawn again from the visible ones (duplicates).
    """
    keep = crop_count(config)
    centre = points.mean(axis=0)
    radius = float(np.linalg.norm(points - centre, axis=1).max())
    best: list[np.ndarray] | None = None
    for _ in range(_VIEW_ATTEMPTS):
        views = []
        for direction in _view_direction_pair(rng, config):
            distance = rng.uniform(config.view_distance_min, config.view_distance_max) * radius
            viewpoint = centre + distance * direction
            cull = normals if config.view_backface_culling else None
            views.append(visible_points(points, cull, viewpoint, config.view_hpr_radius))
        if best is None or min(map(len, views)) > min(map(len, best)):
            best = views
        if min(map(len, best)) >= keep:
            break
    assert best is not None
    clouds = []
    for visible in best:
        if len(visible) >= keep:
            chosen = rng.choice(visible, size=keep, replace=False)
        else:
            extra = rng.choice(visible, size=keep - len(visible), replace=True)
            chosen = rng.permutation(np.concatenate([visible, extra]))
        clouds.append((points[chosen], normals[chosen]))
    return clouds[0], clouds[1]
