"""Tests of ropnet_core.preprocess: cleaning, voxels, normals, sampling, pair normalisation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from synthetic_scenes import room

from ropnet_core.errors import InputError
from ropnet_core.preprocess import (
    as_cloud,
    auto_voxel_size,
    estimate_normals,
    farthest_point_sample,
    finite_rows,
    pair_similarity,
    prepare_cloud,
    range_mask,
    similarity_to_metric,
    voxel_downsample,
)

# ------------------------------------------------------------------------------------------
# Input checks


@pytest.mark.parametrize('shape', [(10, 4), (10,), (10, 3, 1), (10, 2)])
def test_as_cloud_rejects_other_shapes(shape):
    with pytest.raises(InputError, match=r'shape \(N, 3\)'):
        as_cloud(np.zeros(shape))


@pytest.mark.parametrize(
    'values', [np.array([['a', 'b', 'c']]), np.zeros((3, 3), complex), np.zeros((3, 3), bool)]
)
def test_as_cloud_rejects_non_real_dtypes(values):
    with pytest.raises(InputError, match='real numbers'):
        as_cloud(values)


def test_as_cloud_rejects_ragged_lists():
    with pytest.raises(InputError, match='not an array'):
        as_cloud([[0.0, 1.0, 2.0], [1.0]])


def test_finite_rows_flags_any_bad_value():
    cloud = np.ones((5, 6), dtype=np.float32)
    cloud[1, 0] = np.nan
    cloud[2, 5] = np.inf
    cloud[3, 4] = -np.inf
    assert finite_rows(cloud).tolist() == [True, False, False, False, True]
    big = np.full((1, 3), np.finfo(np.float32).max, dtype=np.float32)
    assert finite_rows(big).tolist() == [True]
    assert finite_rows(np.zeros((2, 3), dtype=np.int32)).tolist() == [True, True]


def test_range_mask_bounds_and_off():
    xyz = np.array([[0.5, 0, 0], [0, 2.0, 0], [0, 0, -10.0]])
    assert range_mask(xyz, 1.0, 5.0).tolist() == [False, True, False]
    assert range_mask(xyz, 1.0, 0.0).tolist() == [False, True, True]
    assert range_mask(xyz, 0.0, 0.0).all()


# ------------------------------------------------------------------------------------------
# Voxels


def test_voxel_downsample_means_counts_and_mapping():
    # The grid starts half a voxel below the minimum: cells [-0.25, 0.25), ..., [0.75, 1.25).
    xyz = np.array([[0.0, 0, 0], [0.2, 0, 0], [1.0, 0, 0], [1.1, 0.1, 0], [1.2, 0.2, 0]])
    grid = voxel_downsample(xyz, 0.5)
    assert grid.points.shape == (2, 3)
    np.testing.assert_allclose(grid.points[0], [0.1, 0, 0])
    np.testing.assert_allclose(grid.points[1], [1.1, 0.1, 0])
    np.testing.assert_array_equal(grid.counts, [2, 3])
    np.testing.assert_array_equal(grid.point_voxel, [0, 0, 1, 1, 1])
    assert grid.point_voxel[grid.first_point].tolist() == [0, 1]


def test_voxel_downsample_weights_and_normals():
    xyz = np.array([[0.0, 0, 0], [0.4, 0, 0]])
    normals = np.array([[0.0, 0, 1], [0.0, 1, 0]])
    grid = voxel_downsample(xyz, 10.0, normals, weights=np.array([1.0, 3.0]))
    np.testing.assert_allclose(grid.points, [[0.3, 0, 0]])
    np.testing.assert_allclose(grid.normals, [[0, 0.75, 0.25]])
    np.testing.assert_allclose(grid.counts, [4.0])


def test_voxel_grid_moves_with_the_cloud():
    # A jittered lattice with the voxel equal to its spacing: every point stays in its own
    # cell, well away from cell borders, whatever the scale and offset.
    rng = np.random.default_rng(3)
    cells = np.stack(np.meshgrid(np.arange(6), np.arange(5), np.arange(4), indexing='ij'), -1)
    xyz = cells.reshape(-1, 3) + rng.uniform(-0.2, 0.2, (120, 3))
    base = voxel_downsample(xyz, 1.0)
    for scale, offset in ((0.01, [5.0, -3.0, 2.0]), (250.0, [1e4, 2e4, -3e4])):
        moved = voxel_downsample(xyz * scale + offset, scale)
        np.testing.assert_array_equal(moved.point_voxel, base.point_voxel)
        np.testing.assert_allclose(
            moved.points, base.points * scale + offset, rtol=1e-12, atol=1e-9 * scale
        )


def test_voxel_table_and_sort_paths_agree():
    xyz = room(5000, seed=0)
    table = voxel_downsample(xyz, 0.1)
    # A far outlier (beyond the maximum corner: the grid origin stays) makes the grid box too
    # large for a table; the keys are sorted instead, and the other voxels must not change.
    with_outlier = voxel_downsample(np.vstack([xyz, [[1e5, 1e5, 1e5]]]), 0.1)
    np.testing.assert_array_equal(with_outlier.point_voxel[:-1], table.point_voxel)
    assert with_outlier.point_voxel[-1] == table.points.shape[0]
    np.testing.assert_allclose(with_outlier.points[:-1], table.points, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(with_outlier.counts[:-1], table.counts)
    for grid in (table, with_outlier):
        members = grid.point_voxel[grid.first_point]
        np.testing.assert_array_equal(members, np.arange(grid.points.shape[0]))


def test_voxel_downsample_rejects_overflowing_keys():
    xyz = np.array([[0.0, 0, 0], [1e6, 1e6, 1e6]])
    with pytest.raises(InputError, match='too small'):
        voxel_downsample(xyz, 1e-9)


def test_auto_voxel_size_scales_exactly_and_ignores_outliers():
    xyz = room(5000, seed=0)
    voxel = auto_voxel_size(xyz, 1 / 64)
    assert auto_voxel_size(xyz * 4.0, 1 / 64) == voxel * 4.0
    with_outliers = np.vstack([xyz, [[1e4, 1e4, 1e4]] * 10])
    assert auto_voxel_size(with_outliers, 1 / 64) == pytest.approx(voxel, rel=0.05)
    with pytest.raises(InputError, match='coincide'):
        auto_voxel_size(np.ones((10, 3)), 0.01)


# ------------------------------------------------------------------------------------------
# Normals and sampling


def test_normals_of_a_plane_face_the_sensor():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-1, 1, (500, 2)), np.full(500, 2.0)]
    normals = estimate_normals(plane, cKDTree(plane), 10, 'sensor')
    np.testing.assert_allclose(normals, np.tile([0.0, 0.0, -1.0], (500, 1)), atol=1e-9)


def test_normals_of_a_sphere_point_outward():
    rng = np.random.default_rng(1)
    sphere = rng.normal(size=(2000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    sphere += [10.0, 0, 0]
    normals = estimate_normals(sphere, cKDTree(sphere), 12, 'outward')
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    assert np.einsum('ij,ij->i', normals, sphere - [10.0, 0, 0]).min() > 0.98
    subset = estimate_normals(sphere, cKDTree(sphere), 12, 'outward', subset=np.array([5, 7]))
    np.testing.assert_allclose(subset, normals[[5, 7]])


def test_normals_reject_unknown_orientation():
    xyz = room(200, seed=0)
    with pytest.raises(InputError, match='orient'):
        estimate_normals(xyz, cKDTree(xyz), 8, 'inward')


def test_farthest_point_sample_spreads_over_the_corners():
    rng = np.random.default_rng(2)
    corners = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]])
    xyz = np.vstack([corners[:1], rng.uniform(4, 6, (200, 3)) * [1, 1, 0], corners[1:]])
    picked = farthest_point_sample(xyz, 4)
    assert picked[0] == 0
    assert sorted(picked.tolist()) == [0, 201, 202, 203]
    full = farthest_point_sample(xyz, xyz.shape[0])
    assert sorted(full.tolist()) == list(range(xyz.shape[0]))
    with pytest.raises(InputError, match='m must be'):
        farthest_point_sample(xyz, 0)


# ------------------------------------------------------------------------------------------
# prepare_cloud


def test_prepare_cloud_maps_every_input_point():
    cloud = room(20000, seed=0)
    cloud[::97] = np.nan
    pc = prepare_cloud(cloud, num_points=300, sampling='fps')
    dropped = ~np.isfinite(cloud).all(axis=1)
    assert (pc.input_to_dense[dropped] == -1).all()
    kept = np.flatnonzero(~dropped)
    # Each kept point lies in the voxel of its dense point; each dense point represents one
    # of its own input points.
    gap = np.linalg.norm(cloud[kept] - pc.points[pc.input_to_dense[kept]], axis=1)
    assert gap.max() <= pc.voxel_size_m * np.sqrt(3)
    assert (pc.input_to_dense[pc.dense_to_input] == np.arange(pc.num_dense)).all()
    # The sample: distinct dense points; every dense point knows its nearest sample point.
    assert pc.sample_idx.shape == (300,)
    assert np.unique(pc.sample_idx).shape == (300,)
    _, nearest = cKDTree(pc.points[pc.sample_idx]).query(pc.points)
    np.testing.assert_array_equal(pc.dense_to_sample, nearest)
    assert pc.sample.shape == (300, 6)
    np.testing.assert_allclose(np.linalg.norm(pc.normals, axis=1), 1.0, atol=1e-9)
    values = pc.input_values(np.arange(300, dtype=np.float32), fill=-1.0)
    assert values.shape == (20000,)
    assert (values[dropped] == -1).all()
    np.testing.assert_array_equal(values[kept], pc.dense_to_sample[pc.input_to_dense[kept]])
    with pytest.raises(InputError, match='sample values'):
        pc.input_values(np.zeros(5))
    assert set(pc.timings_s) == {'clean', 'voxel', 'normals', 'sample', 'total'}


def test_prepare_cloud_crops_by_range():
    cloud = room(10000, seed=0)
    ranges = np.linalg.norm(cloud, axis=1)
    pc = prepare_cloud(cloud, min_range_m=1.5, max_range_m=4.0)
    kept = pc.input_to_dense >= 0
    np.testing.assert_array_equal(kept, (ranges >= 1.5) & (ranges <= 4.0))
    assert np.linalg.norm(pc.points, axis=1).max() <= 4.0


def test_prepare_cloud_keeps_given_normals():
    rng = np.random.default_rng(4)
    plane = np.c_[rng.uniform(-1, 1, (3000, 2)), np.zeros(3000)]
    tilted = np.tile([0.0, 0.6, 0.8], (3000, 1))
    pc = prepare_cloud(np.hstack([plane, tilted]), voxel_size_m=0.1)
    np.testing.assert_allclose(pc.normals, np.tile([0.0, 0.6, 0.8], (pc.num_dense, 1)), atol=1e-9)


def test_prepare_cloud_bounds_the_dense_cloud():
    pc = prepare_cloud(room(30000, seed=0), voxel_size_m=0.02, max_dense_points=1500)
    assert pc.num_dense <= 1500
    assert pc.voxel_size_m > 0.02
    kept = pc.input_to_dense >= 0
    assert kept.all()
    gap = np.linalg.norm(room(30000, seed=0) - pc.points[pc.input_to_dense], axis=1)
    assert np.median(gap) < pc.voxel_size_m


def test_prepare_cloud_random_sampling_is_repeatable():
    cloud = room(8000, seed=0)
    a = prepare_cloud(cloud, num_points=200, sampling='random', seed=1)
    b = prepare_cloud(cloud, num_points=200, sampling='random', seed=1)
    c = prepare_cloud(cloud, num_points=200, sampling='random', seed=2)
    np.testing.assert_array_equal(a.sample_idx, b.sample_idx)
    assert not np.array_equal(a.sample_idx, c.sample_idx)


def test_prepare_cloud_small_cloud_uses_every_point():
    cloud = room(100, seed=0)
    pc = prepare_cloud(cloud, num_points=717, voxel_size_m=1e-4, min_points=8)
    assert pc.num_dense == 100
    assert sorted(pc.sample_idx.tolist()) == list(range(100))
    np.testing.assert_array_equal(pc.sample_idx[pc.dense_to_sample], np.arange(100))


@pytest.mark.parametrize(
    'cloud, message',
    [
        (np.zeros((0, 3)), 'too few usable points: 0 of 0'),
        (np.ones((1, 3)), 'too few usable points: 1 of 1'),
        (np.full((500, 3), np.nan), 'too few usable points: 0 of 500'),
        (np.ones((500, 3)), 'coincide'),
        (np.linspace(0, 1, 500)[:, None] * [1.0, 2.0, 3.0], 'collinear'),
        (np.zeros((500, 4)), r'shape \(N, 3\)'),
    ],
)
def test_prepare_cloud_rejects_unusable_clouds(cloud, message):
    with pytest.raises(InputError, match=message):
        prepare_cloud(cloud)


def test_prepare_cloud_rejects_out_of_range_and_sparse_clouds():
    with pytest.raises(InputError, match='finite and in range'):
        prepare_cloud(room(1000, seed=0), max_range_m=0.1)
    with pytest.raises(InputError, match='after voxel downsampling'):
        prepare_cloud(room(1000, seed=0), voxel_size_m=5.0)
    with pytest.raises(InputError, match='sampling'):
        prepare_cloud(room(1000, seed=0), sampling='grid')


# ------------------------------------------------------------------------------------------
# Pair normalisation


def test_pair_similarity_fits_the_pair_in_the_unit_sphere():
    rng = np.random.default_rng(5)
    source = rng.normal(size=(300, 3)) * 40 + 1e3
    target = rng.normal(size=(200, 3)) * 40 + 1e3 + 30
    centre, scale = pair_similarity(source, target)
    np.testing.assert_allclose(centre, 0.5 * (source.mean(0) + target.mean(0)))
    radii = np.linalg.norm(np.vstack([source, target]) - centre, axis=1) * scale
    assert radii.max() == pytest.approx(1.0)
    with pytest.raises(InputError, match='coincide'):
        pair_similarity(np.ones((5, 3)), np.ones((4, 3)))
    with pytest.raises(InputError, match='non-empty'):
        pair_similarity(np.zeros((0, 3)), np.ones((4, 3)))


def test_similarity_to_metric_inverts_the_normalisation():
    rng = np.random.default_rng(6)
    R = Rotation.from_euler('xyz', [20, -35, 10], degrees=True).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [30.0, -12.0, 4.0]
    source = rng.normal(size=(100, 3)) * 50 + [500.0, 200.0, -100.0]
    target = source @ R.T + T[:3, 3]
    centre, scale = pair_similarity(source, target)
    # In the normalised frame the same pair is related by a rigid T_n ...
    src_n, tgt_n = (source - centre) * scale, (target - centre) * scale
    U, _, Vt = np.linalg.svd((src_n - src_n.mean(0)).T @ (tgt_n - tgt_n.mean(0)))
    R_n = Vt.T @ U.T
    T_n = np.eye(4)
    T_n[:3, :3], T_n[:3, 3] = R_n, tgt_n.mean(0) - R_n @ src_n.mean(0)
    # ... with the same rotation, and de-normalising gives back T exactly.
    np.testing.assert_allclose(R_n, R, atol=1e-12)
    np.testing.assert_allclose(T_n[:3, 3], (T[:3, 3] + R @ centre - centre) * scale, atol=1e-10)
    np.testing.assert_allclose(similarity_to_metric(T_n, centre, scale), T, atol=1e-9)
