"""View-based partial pairs: hidden-point removal on a sphere and a cube, the pairs it makes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ropnet_core.config import PairConfig
from ropnet_core.data.modelnet import ShapeSet
from ropnet_core.data.pairs import (
    PairDataset,
    crop_count,
    hidden_point_removal,
    make_pair,
    overlap_labels,
    visible_points,
)
from ropnet_core.data.partiality import _view_direction_pair
from ropnet_core.errors import InputError

VIEW = PairConfig(noise=False, flip=False, partiality='view')


def unit_sphere(count: int, seed: int = 0) -> np.ndarray:
    points = np.random.default_rng(seed).normal(size=(count, 3))
    return points / np.linalg.norm(points, axis=1, keepdims=True)


def cube_faces(per_face: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points inside the six faces of [-1, 1]^3 (away from the edges) and their normals."""
    rng = np.random.default_rng(seed)
    points, normals = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            face = rng.uniform(-0.9, 0.9, (per_face, 3))
            face[:, axis] = sign
            normal = np.zeros((per_face, 3))
            normal[:, axis] = sign
            points.append(face)
            normals.append(normal)
    return np.concatenate(points), np.concatenate(normals)


def test_a_sphere_shows_the_cap_facing_the_camera() -> None:
    points = unit_sphere(3000)
    camera = np.array([2.5, 0.0, 0.0])
    visible = np.zeros(len(points), bool)
    visible[hidden_point_removal(points, camera)] = True
    # From 2.5 radii the camera sees the cap x > 1 / 2.5; beyond its rim the surface faces away.
    assert not visible[points[:, 0] < 0.3].any()
    assert visible[points[:, 0] > 0.45].mean() > 0.97
    assert np.array_equal(hidden_point_removal(points, camera), np.flatnonzero(visible))


@pytest.mark.parametrize(
    ('camera', 'faces'),
    [
        ((4.0, 0.3, -0.2), {(0, 1.0)}),
        ((3.0, 2.5, 0.0), {(0, 1.0), (1, 1.0)}),
        ((-2.0, -3.0, 2.5), {(0, -1.0), (1, -1.0), (2, 1.0)}),
    ],
)
def test_a_cube_shows_only_the_faces_turned_to_the_camera(
    camera: tuple[float, float, float], faces: set[tuple[int, float]]
) -> None:
    points, normals = cube_faces()
    camera = np.array(camera)
    on_faces = [points[:, axis] == sign for axis, sign in faces]
    facing = ((camera - points) * normals).sum(1) > 0
    # Hidden-point removal alone, with a small radius: the faces turned to the camera stay; a
    # face seen from behind keeps at most a band along its edge with a face seen (the
    # silhouette), and a face that shares no edge with one seen keeps nothing. (The default
    # radius widens that band, which back-face culling then removes.)
    hpr = np.zeros(len(points), bool)
    hpr[hidden_point_removal(points, camera, radius_factor=3.0)] = True
    assert all(hpr[on_face].mean() > 0.9 for on_face in on_faces)
    leaked = points[hpr & ~facing]
    near_edge = np.zeros(len(leaked), bool)
    for axis, sign in faces:
        near_edge |= np.abs(leaked[:, axis] - sign) < 0.3
    assert near_edge.all()
    for axis in range(3):
        for sign in (-1.0, 1.0):
            if {a for a, _ in faces} == {axis} and (axis, sign) not in faces:
                assert not hpr[points[:, axis] == sign].any(), (axis, sign)
    # With back-face culling no point of a face turned away is left, and the faces turned to
    # the camera stay.
    visible = np.zeros(len(points), bool)
    visible[visible_points(points, normals, camera)] = True
    assert not visible[~facing].any()
    assert all(visible[on_face].mean() > 0.9 for on_face in on_faces)


def test_hidden_point_removal_rejects_bad_input() -> None:
    points = unit_sphere(50)
    with pytest.raises(InputError, match='points must be'):
        hidden_point_removal(points[:3], np.zeros(3) + 3)
    with pytest.raises(InputError, match='viewpoint must be'):
        hidden_point_removal(points, np.zeros(2))
    with pytest.raises(InputError, match='a point lies at the viewpoint'):
        hidden_point_removal(points, points[4])
    with pytest.raises(InputError, match='radius_factor'):
        hidden_point_removal(points, np.array([3.0, 0, 0]), radius_factor=1.0)
    with pytest.raises(InputError, match='no convex hull'):
        flat = np.c_[points[:, :2], np.zeros(len(points))]
        hidden_point_removal(flat, np.array([0.0, 0.0, 0.0]) + [5.0, 0.0, 0.0])


def test_camera_directions_lie_the_configured_angle_apart() -> None:
    rng = np.random.default_rng(0)
    config = dataclasses.replace(VIEW, view_angle_min_deg=25.0, view_angle_max_deg=35.0)
    angles = []
    for _ in range(200):
        first, second = _view_direction_pair(rng, config)
        assert np.linalg.norm(first) == pytest.approx(1.0)
        assert np.linalg.norm(second) == pytest.approx(1.0)
        angles.append(np.degrees(np.arccos(np.clip(first @ second, -1, 1))))
    assert 25.0 - 1e-6 <= min(angles) and max(angles) <= 35.0 + 1e-6
    assert max(angles) - min(angles) > 8.0


def test_view_pairs_are_one_sided_views_with_their_overlap_labels() -> None:
    # A camera at 2-3 radii sees 25-33 % of a sphere: 4096 points show more than 717.
    sphere = unit_sphere(4096, seed=1)
    for index in range(3):
        pair = make_pair(sphere, sphere, VIEW, np.random.default_rng([0, index]), False)
        assert pair.src.shape == pair.tgt.shape == (crop_count(VIEW), 6)
        # The target is not moved: its points lie on a cap seen from 2-3 radii, so within
        # one hemisphere, which a 70 % plane crop never is.
        target = pair.tgt[:, :3].astype(np.float64)
        axis = target.mean(0) / np.linalg.norm(target.mean(0))
        assert (target @ axis).min() > 0.0
        assert len(np.unique(pair.src, axis=0)) == len(pair.src)  # enough points: no repeats
        # Labels: a neighbour within overlap_threshold under T_gt.
        overlap_src, overlap_tgt = overlap_labels(pair.src, pair.tgt, pair.T_gt, 0.05)
        assert (overlap_src == pair.overlap_src).mean() > 0.995
        assert (overlap_tgt == pair.overlap_tgt).mean() > 0.995
        assert 0.1 < pair.overlap_src.mean() < 1.0
    cropped = make_pair(
        sphere, sphere, dataclasses.replace(VIEW, partiality='crop'), np.random.default_rng(0), 0
    )
    target = cropped.tgt[:, :3].astype(np.float64)
    axis = target.mean(0) / np.linalg.norm(target.mean(0))
    assert (target @ axis).min() < 0.0


def test_view_pairs_are_deterministic_per_seed_and_index() -> None:
    points, normals = cube_faces(300)
    shapes = ShapeSet(
        points=np.stack([points, -points]).astype(np.float32),
        normals=np.stack([normals, -normals]).astype(np.float32),
        labels=np.array([0, 1]),
        names=['cube', 'inverted'],
        symmetric_mask=np.zeros(2, bool),
    )
    config = dataclasses.replace(VIEW, num_points=512, noise=True)
    first = PairDataset(shapes, config, train=False, seed=3, num_pairs=4)
    again = PairDataset(shapes, config, train=False, seed=3, num_pairs=4)
    for i in range(4):
        a, b = first.pair(i), again.pair(i)
        for name in ('src', 'tgt', 'T_gt', 'overlap_src', 'overlap_tgt'):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(first.pair(0).src, first.pair(2).src)  # same shape, other pair
    other_seed = PairDataset(shapes, config, train=False, seed=4, num_pairs=4)
    assert not np.array_equal(first.pair(0).src, other_seed.pair(0).src)
    mixed = dataclasses.replace(config, partiality='mixed', view_fraction=0.5)
    assert PairDataset(shapes, mixed, train=False, seed=3, num_pairs=2)[1]['src'].shape == (
        crop_count(config),
        6,
    )


def test_too_few_visible_points_repeat_visible_ones() -> None:
    # 600 sphere points show about 230 to a camera; the crop protocol's 717 of 1024 need more.
    sphere = unit_sphere(1100, seed=2)[:600]
    config = dataclasses.replace(VIEW, num_points=600)
    pair = make_pair(sphere, sphere, config, np.random.default_rng(5), False)
    assert pair.tgt.shape == (crop_count(config), 6)
    distinct = np.unique(pair.tgt[:, :3], axis=0)
    assert len(distinct) < len(pair.tgt)
    # Every point, repeated or not, is a visible point of the shape.
    distance, _ = cKDTree(sphere).query(distinct.astype(np.float64))
    assert distance.max() < 1e-6


def test_bad_view_configs_raise_input_error() -> None:
    sphere = unit_sphere(2048)
    for change, message in (
        ({'partiality': 'side'}, 'partiality must be one of'),
        ({'view_distance_min': 0.5}, 'view_distance_min must be > 1'),
        ({'view_distance_min': 4.0}, 'view_distance_min <= view_distance_max'),
        ({'view_angle_max_deg': 200.0}, 'view_angle_max_deg <= 180'),
        ({'partiality': 'mixed', 'view_fraction': 1.5}, r'view_fraction must lie in \[0, 1\]'),
        ({'view_hpr_radius': 0.5}, 'view_hpr_radius must be > 1'),
    ):
        config = dataclasses.replace(VIEW, **change)
        with pytest.raises(InputError, match=message):
            make_pair(sphere, sphere, config, np.random.default_rng(0), False)
