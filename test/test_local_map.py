"""The local map: bounded voxels, radius pruning, normals, and ICP onto it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ropnet_core.errors import InputError
from ropnet_core.local_map import LocalMap, LocalMapConfig, register_to_map


def room(num_points: int = 20000, seed: int = 0) -> np.ndarray:
    """(N, 3) points on a floor and three walls of a 20 m x 16 m room with a 2 m box."""
    rng = np.random.default_rng(seed)
    n = num_points // 5
    floor = np.c_[rng.uniform(-10, 10, n), rng.uniform(-8, 8, n), np.zeros(n)]
    wall_x = np.c_[np.full(n, 10.0), rng.uniform(-8, 8, n), rng.uniform(0, 4, n)]
    wall_y = np.c_[rng.uniform(-10, 10, n), np.full(n, 8.0), rng.uniform(0, 4, n)]
    wall_back = np.c_[np.full(n, -10.0), rng.uniform(-8, 8, n), rng.uniform(0, 4, n)]
    box = rng.uniform(-1, 1, (n, 3)) * [1, 1, 0] + [3, -2, 1]
    box[:, 2] = rng.uniform(0, 2, n)
    box[: n // 2, 0] = 2.0
    box[n // 2 :, 1] = -1.0
    return np.concatenate([floor, wall_x, wall_y, wall_back, box])


def test_each_voxel_keeps_at_most_the_cap_and_its_first_points() -> None:
    local_map = LocalMap(LocalMapConfig(voxel_size_m=1.0, max_points_per_voxel=5))
    first = np.full((3, 3), 0.5) + np.arange(3)[:, None] * 0.1
    local_map.update(first, np.zeros(3))
    local_map.update(np.full((10, 3), 0.25), np.zeros(3))
    assert local_map.num_points == 5
    assert local_map.num_voxels == 1
    # The three points that came first stay; two of the later ones fill the voxel.
    held = {tuple(p) for p in np.round(local_map.points, 6)}
    assert {tuple(p) for p in np.round(first, 6)} <= held


def test_memory_bound_over_many_frames() -> None:
    config = LocalMapConfig(voxel_size_m=0.5, max_points_per_voxel=4, radius_m=12.0)
    local_map = LocalMap(config)
    points = room()
    for k in range(6):
        noise = np.random.default_rng(k).normal(0, 0.01, points.shape)
        local_map.update(points + noise, [0, 0, 1])
    counts = local_map.points_per_voxel()
    assert counts.max() == 4
    assert local_map.num_points == counts.sum() <= 4 * local_map.num_voxels
    assert local_map.num_points <= config.max_points


def test_points_beyond_the_radius_of_the_sensor_are_dropped() -> None:
    local_map = LocalMap(LocalMapConfig(voxel_size_m=0.5, radius_m=6.0))
    points = room()
    local_map.update(points, np.zeros(3))
    assert np.linalg.norm(local_map.points, axis=1).max() <= 6.0
    before = local_map.num_points
    local_map.update(np.zeros((0, 3)), np.array([8.0, 0.0, 0.0]))
    distance = np.linalg.norm(local_map.points - [8.0, 0.0, 0.0], axis=1)
    assert 0 < local_map.num_points < before
    assert distance.max() <= 6.0
    assert local_map.tree is not None and local_map.tree.n == local_map.num_points
    local_map.clear()
    assert local_map.num_points == 0 and local_map.tree is None


def test_normals_are_unit_and_follow_the_surfaces() -> None:
    local_map = LocalMap(LocalMapConfig(voxel_size_m=0.5))
    local_map.update(room(), np.zeros(3))
    normals = local_map.normals
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    on_floor = (local_map.points[:, 2] == 0.0) & (np.abs(local_map.points[:, 0]) < 9.0)
    on_floor &= np.abs(local_map.points[:, 1]) < 7.0
    on_floor &= np.linalg.norm(local_map.points[:, :2] - [2.5, -1.5], axis=1) > 2.5
    assert np.median(np.abs(normals[on_floor, 2])) > 0.99


def test_points_too_far_to_hash_are_refused() -> None:
    local_map = LocalMap(LocalMapConfig(voxel_size_m=1e-3, radius_m=1e6))
    with pytest.raises(InputError, match='cannot be hashed'):
        local_map.update(np.array([[2000.0, 0.0, 0.0]]), np.zeros(3))
    with pytest.raises(InputError, match='voxel_size_m'):
        LocalMapConfig(voxel_size_m=0.0)


def test_register_to_map_recovers_an_offset_and_reports_inliers() -> None:
    local_map = LocalMap(LocalMapConfig(voxel_size_m=0.5))
    scene = room()
    local_map.update(scene, np.zeros(3))
    T_true = np.eye(4)
    T_true[:3, :3] = Rotation.from_euler('z', 3.0, degrees=True).as_matrix()
    T_true[:3, 3] = [0.4, -0.3, 0.05]
    # The source is the scene seen from the true pose (a fresh sample).
    source = (room(seed=1) - T_true[:3, 3]) @ T_true[:3, :3]
    alignment = register_to_map(
        source, local_map, np.eye(4), max_corr_dist=2.0, fitness_dist=0.25, max_iters=30
    )
    T = alignment.icp.T_target_source
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.02
    assert alignment.icp.fitness > 0.95
    assert alignment.inlier.shape == (source.shape[0],) and alignment.inlier.mean() > 0.95
    assert np.linalg.eigvalsh(alignment.information)[0] > 0.0
    with pytest.raises(InputError, match='empty'):
        register_to_map(source, LocalMap(), np.eye(4), max_corr_dist=1.0, fitness_dist=0.2)
