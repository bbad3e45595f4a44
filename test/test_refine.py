"""Tests of ropnet_core.refine: point-to-plane ICP and alignment quality."""

from __future__ import annotations

import numpy as np
import pytest
from icp_double import make_transform as transform
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from synthetic_scenes import errors, room

from ropnet_core.errors import InputError
from ropnet_core.preprocess import prepare_cloud
from ropnet_core.refine import (
    alignment_quality,
    condition_ratio,
    multi_start_icp,
    perturbed_starts,
    point_to_plane_icp,
    point_to_plane_information,
    principal_axes,
    rotation_from_vector,
    rotations_from_vectors,
    turned_starts,
)


@pytest.fixture(scope='module')
def scan_pair():
    """Two independent scans of one room: target in the world, source from a moved sensor."""
    T_gt = transform((2.0, -3.0, 8.0), (0.3, -0.2, 0.1))
    target = room(30000, seed=1)
    world = room(30000, seed=2)
    source = (world - T_gt[:3, 3]) @ T_gt[:3, :3]
    return source, target, T_gt


def test_rotation_from_vector_matches_scipy():
    for omega in ([0.1, -0.2, 0.3], [2.5, 0.0, 0.0], [1e-14, 0, 0]):
        np.testing.assert_allclose(
            rotation_from_vector(np.array(omega)),
            Rotation.from_rotvec(omega).as_matrix(),
            atol=1e-12,
        )


@pytest.mark.parametrize('scale, offset', [(1.0, 0.0), (0.01, 3.0), (1000.0, 1e5)])
@pytest.mark.parametrize(
    'perturbation', [((1.0, 1.0, -2.0), (0.1, 0.1, -0.05)), ((-3.0, 0.0, 4.0), (-0.15, 0.05, 0.1))]
)
def test_icp_lowers_the_error_of_a_perturbed_start(scan_pair, scale, offset, perturbation):
    source, target, T_gt = scan_pair
    # Express everything in other units and around another origin: results must follow.
    shift = np.array([offset, -offset, 0.5 * offset])
    src = prepare_cloud(source * scale)
    tgt = prepare_cloud(target * scale + shift)
    T_gt_s = T_gt.copy()
    T_gt_s[:3, 3] = T_gt[:3, 3] * scale + shift
    # Perturb in the source frame, whose origin is near the points.
    delta = transform(perturbation[0], np.array(perturbation[1]) * scale)
    T_init = T_gt_s @ delta
    voxel = max(src.voxel_size_m, tgt.voxel_size_m)
    result = point_to_plane_icp(
        src.points,
        tgt.points,
        tgt.normals,
        T_init,
        max_corr_dist=3 * voxel,
        fitness_dist=voxel,
        max_iters=15,
        huber_delta=voxel,
        target_tree=tgt.tree,
    )
    rot0, trans0 = errors(T_init, T_gt_s)
    rot, trans = errors(result.T_target_source, T_gt_s)
    assert rot < 0.1 < rot0
    assert trans < 0.01 * scale < trans0
    assert result.converged
    assert 1 <= result.num_iters <= 15
    assert result.fitness > 0.95
    assert result.fitness >= result.initial_fitness
    assert result.inlier_rmse < 0.5 * voxel
    R = result.T_target_source[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_fine_gate_ignores_what_does_not_overlap():
    # The source sees a slab 0.55 m (about 3 voxels) above the floor that the target lacks:
    # inside the wide gate it drags the estimate, outside the fine gate it is ignored.
    rng = np.random.default_rng(7)
    T_gt = transform((2.0, -3.0, 8.0), (0.3, -0.2, 0.1))
    slab = np.c_[rng.uniform(-4, 0, 6000), rng.uniform(-3, 3, 6000), np.full(6000, -0.45)]
    source = (np.vstack([room(30000, seed=2), slab]) - T_gt[:3, 3]) @ T_gt[:3, :3]
    src, tgt = prepare_cloud(source), prepare_cloud(room(30000, seed=1))
    voxel = max(src.voxel_size_m, tgt.voxel_size_m)
    T_init = T_gt @ transform((2.0, -2.0, 1.0), (0.1, 0.05, -0.05))
    kwargs = {'max_corr_dist': 6 * voxel, 'fitness_dist': voxel, 'target_tree': tgt.tree}
    wide = point_to_plane_icp(src.points, tgt.points, tgt.normals, T_init, **kwargs)
    staged = point_to_plane_icp(
        src.points, tgt.points, tgt.normals, T_init, final_corr_dist=2 * voxel, **kwargs
    )
    rot_wide, trans_wide = errors(wide.T_target_source, T_gt)
    rot, trans = errors(staged.T_target_source, T_gt)
    assert rot < 0.2 and rot_wide > 1.0
    assert trans < 0.01 and trans_wide > 0.05


def test_icp_builds_its_own_tree_and_zero_iterations_only_measure(scan_pair):
    source, target, T_gt = scan_pair
    src, tgt = prepare_cloud(source), prepare_cloud(target)
    T_init = transform((0.5, 0, 0), (0.05, 0, 0)) @ T_gt
    kwargs = {'max_corr_dist': 0.5, 'fitness_dist': 0.2}
    with_tree = point_to_plane_icp(
        src.points, tgt.points, tgt.normals, T_init, target_tree=tgt.tree, **kwargs
    )
    without = point_to_plane_icp(src.points, tgt.points, tgt.normals, T_init, **kwargs)
    np.testing.assert_allclose(with_tree.T_target_source, without.T_target_source, atol=1e-12)
    zero = point_to_plane_icp(src.points, tgt.points, tgt.normals, T_init, max_iters=0, **kwargs)
    np.testing.assert_array_equal(zero.T_target_source, T_init)
    assert zero.num_iters == 0
    assert zero.fitness == zero.initial_fitness == with_tree.initial_fitness


def test_icp_on_a_single_plane_stays_finite_and_rigid():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-1, 1, (2000, 2)), np.zeros(2000)]
    normals = np.tile([0.0, 0.0, 1.0], (2000, 1))
    T_init = transform((0, 0, 0), (0.01, 0.02, 0.05))
    result = point_to_plane_icp(
        plane, plane, normals, T_init, max_corr_dist=0.2, fitness_dist=0.05
    )
    T = result.T_target_source
    assert np.isfinite(T).all()
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert abs(T[2, 3]) < 1e-6  # the observable direction is corrected ...
    np.testing.assert_allclose(T[:2, 3], [0.01, 0.02], atol=1e-6)  # ... the others kept


def test_icp_without_correspondences_returns_the_start():
    rng = np.random.default_rng(1)
    target = rng.uniform(-1, 1, (500, 3))
    normals = np.tile([0.0, 0.0, 1.0], (500, 1))
    far = target + 100.0
    result = point_to_plane_icp(
        far, target, normals, np.eye(4), max_corr_dist=0.1, fitness_dist=0.1
    )
    np.testing.assert_array_equal(result.T_target_source, np.eye(4))
    assert result.fitness == 0.0
    assert result.inlier_rmse == float('inf')
    assert not result.converged


def test_icp_rejects_bad_arguments():
    pts = np.zeros((10, 3))
    with pytest.raises(InputError, match='T_init'):
        point_to_plane_icp(pts, pts, pts, np.full((4, 4), np.nan), max_corr_dist=1, fitness_dist=1)
    with pytest.raises(InputError, match='target_normals'):
        point_to_plane_icp(pts, pts, pts[:5], np.eye(4), max_corr_dist=1, fitness_dist=1)
    with pytest.raises(InputError, match=r'\(N, 3\)'):
        point_to_plane_icp(np.zeros((10, 4)), pts, pts, np.eye(4), max_corr_dist=1, fitness_dist=1)
    with pytest.raises(InputError, match='positive'):
        point_to_plane_icp(pts, pts, pts, np.eye(4), max_corr_dist=0, fitness_dist=1)
    with pytest.raises(InputError, match='positive'):
        point_to_plane_icp(
            pts, pts, pts, np.eye(4), max_corr_dist=1, fitness_dist=1, final_corr_dist=-1.0
        )
    for damping in (-0.1, float('nan')):
        with pytest.raises(InputError, match='step_damping'):
            point_to_plane_icp(
                pts, pts, pts, np.eye(4), max_corr_dist=1, fitness_dist=1, step_damping=damping
            )


def test_alignment_quality_counts_inliers():
    rng = np.random.default_rng(2)
    target = rng.uniform(-1, 1, (1000, 3))
    tree = cKDTree(target)
    assert alignment_quality(target, tree, np.eye(4), 0.01) == (1.0, 0.0)
    half = np.vstack([target[:500], target[:500] + 10.0])
    fitness, rmse = alignment_quality(half, tree, np.eye(4), 0.01)
    assert fitness == 0.5 and rmse == 0.0
    shifted = transform((0, 0, 0), (0.003, 0, 0))
    fitness, rmse = alignment_quality(target, tree, shifted, 0.01)
    assert fitness == 1.0 and 0 < rmse <= 0.003 + 1e-12
    assert alignment_quality(target + 10.0, tree, np.eye(4), 0.01) == (0.0, float('inf'))
    assert alignment_quality(np.zeros((0, 3)), tree, np.eye(4), 0.01) == (0.0, float('inf'))


def test_information_matrix_measures_how_well_the_geometry_pins_the_motion(scan_pair):
    source, target, T_gt = scan_pair
    src, tgt = prepare_cloud(source), prepare_cloud(target)
    voxel = max(src.voxel_size_m, tgt.voxel_size_m)
    result = point_to_plane_icp(
        src.points,
        tgt.points,
        tgt.normals,
        T_gt,
        max_corr_dist=2 * voxel,
        fitness_dist=voxel,
        target_tree=tgt.tree,
    )
    info = result.information
    assert info.shape == (6, 6)
    np.testing.assert_allclose(info, info.T, atol=1e-12)
    assert np.trace(info[3:, 3:]) == pytest.approx(1.0)
    assert 0.06 < result.condition_ratio <= 1.0
    assert result.condition_ratio == condition_ratio(info)
    # Unrefined: the same matrix at the returned transform.
    again = point_to_plane_information(
        src.points, tgt.points, tgt.normals, result.T_target_source, max_corr_dist=2 * voxel
    )
    np.testing.assert_allclose(again, info, atol=1e-9)
    # A single plane leaves in-plane translation and yaw free.
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-1, 1, (2000, 2)), np.zeros(2000)]
    normals = np.tile([0.0, 0.0, 1.0], (2000, 1))
    flat = point_to_plane_icp(
        plane, plane, normals, np.eye(4), max_corr_dist=0.2, fitness_dist=0.05
    )
    assert flat.fitness == 1.0 and flat.condition_ratio < 1e-12


def test_condition_ratio_is_never_nan():
    assert condition_ratio(np.eye(6)) == 1.0
    assert condition_ratio(np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 0.01])) == pytest.approx(0.01)
    assert condition_ratio(np.zeros((6, 6))) == 0.0
    assert condition_ratio(np.full((6, 6), np.nan)) == 0.0
    assert condition_ratio(np.eye(3)) == 0.0
    rng = np.random.default_rng(1)
    far = point_to_plane_icp(
        rng.uniform(-1, 1, (100, 3)) + 100.0,
        rng.uniform(-1, 1, (100, 3)),
        np.tile([0.0, 0.0, 1.0], (100, 1)),
        np.eye(4),
        max_corr_dist=0.1,
        fitness_dist=0.1,
    )
    np.testing.assert_array_equal(far.information, np.zeros((6, 6)))
    assert far.condition_ratio == 0.0


def _bumpy_ellipsoid(count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(count, 3) points and outward unit normals of a smooth asymmetric closed surface.

    Sampled at random directions, so two seeds give two different sparse samples of it.
    """
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)

    def radius(u: np.ndarray) -> np.ndarray:
        return 1.0 + 0.25 * u[:, 0] * u[:, 1] + 0.2 * u[:, 2] ** 2 + 0.1 * u[:, 0]

    axes = np.array([1.0, 0.7, 0.5])
    points = d * radius(d)[:, None] * axes
    # Normals: cross product of the surface's derivatives along two tangent directions.
    eps = 1e-5
    first = np.cross(d, [0.0, 0.0, 1.0]) + 1e-3 * np.cross(d, [1.0, 0.0, 0.0])
    first /= np.linalg.norm(first, axis=1, keepdims=True)
    second = np.cross(d, first)
    tangents = []
    for direction in (first, second):
        shifted = d + eps * direction
        shifted /= np.linalg.norm(shifted, axis=1, keepdims=True)
        tangents.append((shifted * radius(shifted)[:, None] * axes - points) / eps)
    normals = np.cross(tangents[0], tangents[1])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals *= np.sign(np.einsum('ij,ij->i', normals, points))[:, None]
    return points, normals


def _vase(count: int, seed: int, noise: float = 0.003) -> np.ndarray:
    """(count, 3) noisy samples of a surface of revolution about z (radius varies with z)."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.0, 1.0, count)
    angle = rng.uniform(0.0, 2.0 * np.pi, count)
    radius = 0.3 + 0.1 * np.sin(3.0 * z) + 0.05 * z
    points = np.stack([radius * np.cos(angle), radius * np.sin(angle), z], axis=1)
    return points + rng.normal(0.0, noise, points.shape)


def test_step_damping_keeps_the_start_along_a_direction_the_geometry_leaves_free():
    # Source and target sample one vase independently: its turn about z is not observable,
    # so the estimate should keep the start's 12 deg there and only correct the tilt.
    target = prepare_cloud(_vase(20000, seed=2))
    start = transform((0.0, 0.0, 12.0), (0.0, 0.0, 0.0)) @ transform(
        (4.0, -3.0, 0.0), (0.0, 0.0, 0.0)
    )
    drift = {0.0: [], 0.03: []}
    for seed in (1, 10, 11):
        source = prepare_cloud(_vase(20000, seed=seed))
        voxel = max(source.voxel_size_m, target.voxel_size_m)
        for damping, drifts in drift.items():
            result = point_to_plane_icp(
                source.points,
                target.points,
                target.normals,
                start,
                max_corr_dist=6 * voxel,
                final_corr_dist=2 * voxel,
                fitness_dist=1.5 * voxel,
                max_iters=10,
                target_tree=target.tree,
                source_normals=source.normals,
                step_damping=damping,
            )
            R = result.T_target_source[:3, :3]
            assert np.degrees(np.arccos(min(R[2, 2], 1.0))) < 0.2  # tilt corrected
            drifts.append(abs(np.degrees(np.arctan2(R[1, 0], R[0, 0])) - 12.0))
    assert max(drift[0.03]) < 0.3
    assert sum(drift[0.0]) > 3 * sum(drift[0.03])  # Gauss-Newton follows the noise


@pytest.mark.parametrize('damping', [0.03, 0.1])
def test_step_damping_still_converges_where_the_geometry_constrains_all(scan_pair, damping):
    source, target, T_gt = scan_pair
    src, tgt = prepare_cloud(source), prepare_cloud(target)
    voxel = max(src.voxel_size_m, tgt.voxel_size_m)
    T_init = T_gt @ transform((2.0, -1.0, 3.0), (0.1, -0.1, 0.05))
    result = point_to_plane_icp(
        src.points,
        tgt.points,
        tgt.normals,
        T_init,
        max_corr_dist=3 * voxel,
        fitness_dist=voxel,
        max_iters=15,
        target_tree=tgt.tree,
        step_damping=damping,
    )
    rot, trans = errors(result.T_target_source, T_gt)
    assert rot < 0.1 and trans < 0.01


def test_symmetric_objective_drifts_less_from_the_truth_on_sparse_curved_samples():
    # Two independent sparse samples of one curved surface, already aligned: point-to-plane's
    # curvature bias moves the estimate away from the truth; the symmetric objective much less.
    drift = {'plane': [], 'symmetric': []}
    for seed in range(6):
        source, source_normals = _bumpy_ellipsoid(700, seed)
        target, target_normals = _bumpy_ellipsoid(700, 100 + seed)
        keep = source[:, 0] < 0.5  # a partial source
        for name, normals in (('plane', None), ('symmetric', source_normals[keep])):
            result = point_to_plane_icp(
                source[keep],
                target,
                target_normals,
                np.eye(4),
                max_corr_dist=0.2,
                fitness_dist=0.05,
                max_iters=20,
                source_normals=normals,
            )
            drift[name].append(errors(result.T_target_source, np.eye(4)))
    plane = np.array(drift['plane'])
    symmetric = np.array(drift['symmetric'])
    # Measured: plane 0.30-0.55 deg and 3-4 mm, symmetric < 0.02 deg and < 0.1 mm.
    assert plane[:, 0].mean() > 0.1
    assert symmetric[:, 0].mean() < 0.3 * plane[:, 0].mean()
    assert symmetric[:, 1].mean() < 0.3 * plane[:, 1].mean()


def test_symmetric_objective_recovers_a_perturbed_start(scan_pair):
    source, target, T_gt = scan_pair
    src, tgt = prepare_cloud(source), prepare_cloud(target)
    start = transform((1.0, 1.0, -2.0), (0.1, 0.1, -0.05)) @ T_gt
    result = point_to_plane_icp(
        src.points,
        tgt.points,
        tgt.normals,
        start,
        max_corr_dist=0.3,
        final_corr_dist=0.1,
        fitness_dist=0.05,
        max_iters=20,
        source_normals=src.normals,
    )
    rot, trans = errors(result.T_target_source, T_gt)
    assert rot < 0.3 and trans < 0.02
    with pytest.raises(InputError, match='source_normals must match'):
        point_to_plane_icp(
            src.points,
            tgt.points,
            tgt.normals,
            start,
            max_corr_dist=0.3,
            fitness_dist=0.05,
            source_normals=src.normals[:10],
        )


# ------------------------------------------------------------------------------------------
# Several starts at once


def test_rotations_from_vectors_match_the_single_version():
    omega = np.array([[0.1, -0.2, 0.3], [2.5, 0.0, 0.0], [1e-14, 0.0, 0.0], [0.0, 0.0, 0.0]])
    for R, w in zip(rotations_from_vectors(omega), omega):
        np.testing.assert_allclose(R, rotation_from_vector(w), atol=1e-12)


@pytest.mark.parametrize('count', [0, 8, 14, 20])
def test_perturbed_starts_turn_in_place_by_the_angle(count):
    T = transform((10.0, -20.0, 5.0), (1.0, 2.0, 3.0))
    pivot = np.array([0.5, -1.0, 2.0])
    starts = perturbed_starts(T, pivot, count, np.deg2rad(25.0))
    assert starts.shape == (1 + count, 4, 4)
    np.testing.assert_array_equal(starts[0], T)
    axes = []
    for start in starts[1:]:
        relative = start @ np.linalg.inv(T)
        np.testing.assert_allclose(relative[:3, :3].T @ relative[:3, :3], np.eye(3), atol=1e-12)
        rotvec = Rotation.from_matrix(relative[:3, :3]).as_rotvec()
        assert np.degrees(np.linalg.norm(rotvec)) == pytest.approx(25.0, abs=1e-9)
        np.testing.assert_allclose(relative[:3, :3] @ pivot + relative[:3, 3], pivot, atol=1e-12)
        axes.append(rotvec / np.linalg.norm(rotvec))
    # Distinct axes, and the same starts every time.
    if count > 1:
        gram = np.array(axes) @ np.array(axes).T
        assert (gram[~np.eye(count, dtype=bool)] < 0.999).all()
    np.testing.assert_array_equal(perturbed_starts(T, pivot, count, np.deg2rad(25.0)), starts)


@pytest.mark.parametrize('symmetric, damping', [(False, 0.0), (True, 0.0), (True, 0.03)])
def test_one_start_steps_exactly_like_single_gate_icp(scan_pair, symmetric, damping):
    source, target, T_gt = scan_pair
    src, tgt = prepare_cloud(source), prepare_cloud(target)
    voxel = max(src.voxel_size_m, tgt.voxel_size_m)
    T_init = T_gt @ transform((2.0, -1.0, 3.0), (0.1, -0.1, 0.05))
    normals = src.normals if symmetric else None
    single = point_to_plane_icp(
        src.points,
        tgt.points,
        tgt.normals,
        T_init,
        max_corr_dist=3 * voxel,
        fitness_dist=voxel,
        max_iters=6,
        target_tree=tgt.tree,
        rotation_tol_rad=0.0,
        translation_tol=0.0,
        source_normals=normals,
        step_damping=damping,
    )
    T, fitness, rmse = multi_start_icp(
        src.points,
        tgt.points,
        tgt.normals,
        T_init[None],
        max_corr_dist=3 * voxel,
        fitness_dist=voxel,
        max_iters=6,
        target_tree=tgt.tree,
        source_normals=normals,
        step_damping=damping,
    )
    assert single.num_iters == 6
    np.testing.assert_allclose(T[0], single.T_target_source, atol=1e-9)
    assert fitness[0] == pytest.approx(single.fitness, abs=1e-3)
    assert rmse[0] == pytest.approx(single.inlier_rmse, rel=1e-3)


def test_the_start_in_the_right_basin_fits_best(scan_pair):
    source, target, T_gt = scan_pair
    src, tgt = prepare_cloud(source), prepare_cloud(target)
    voxel = max(src.voxel_size_m, tgt.voxel_size_m)
    subset = src.points[::8]
    starts = np.stack(
        [
            T_gt @ transform((0.0, 0.0, angle), (0.0, 0.0, 0.0))
            for angle in (170.0, 90.0, 3.0, -120.0)
        ]
    )
    kwargs = {
        'max_corr_dist': 3 * voxel,
        'fitness_dist': voxel,
        'max_iters': 8,
        'target_tree': tgt.tree,
    }
    T, fitness, rmse = multi_start_icp(subset, tgt.points, tgt.normals, starts, **kwargs)
    assert int(np.argmax(fitness)) == 2 and fitness[2] > 0.9
    assert errors(T[2], T_gt)[0] < 0.2
    assert np.isfinite(rmse[2]) and rmse[2] < voxel
    # The starts are independent: each alone steps exactly as it does among the others.
    for i in range(len(starts)):
        alone = multi_start_icp(subset, tgt.points, tgt.normals, starts[i : i + 1], **kwargs)
        np.testing.assert_allclose(alone[0][0], T[i], atol=1e-9)
        assert alone[1][0] == fitness[i]


def test_multi_start_icp_rejects_bad_arguments():
    pts = np.zeros((10, 3))
    starts = np.eye(4)[None]
    with pytest.raises(InputError, match='starts'):
        multi_start_icp(pts, pts, pts, np.eye(4), max_corr_dist=1, fitness_dist=1)
    with pytest.raises(InputError, match='starts'):
        multi_start_icp(pts, pts, pts, np.full((2, 4, 4), np.nan), max_corr_dist=1, fitness_dist=1)
    with pytest.raises(InputError, match='target_normals'):
        multi_start_icp(pts, pts, pts[:5], starts, max_corr_dist=1, fitness_dist=1)
    with pytest.raises(InputError, match='source_normals'):
        multi_start_icp(
            pts, pts, pts, starts, max_corr_dist=1, fitness_dist=1, source_normals=pts[:3]
        )
    with pytest.raises(InputError, match='positive'):
        multi_start_icp(pts, pts, pts, starts, max_corr_dist=0, fitness_dist=1)
    with pytest.raises(InputError, match='step_damping'):
        multi_start_icp(pts, pts, pts, starts, max_corr_dist=1, fitness_dist=1, step_damping=-1.0)


def test_multi_start_icp_without_correspondences_keeps_the_starts():
    rng = np.random.default_rng(0)
    target = rng.normal(size=(200, 3))
    normals = target / np.linalg.norm(target, axis=1, keepdims=True)
    starts = perturbed_starts(np.eye(4), np.zeros(3), 3, 0.3)
    starts[:, :3, 3] += 100.0  # far from everything
    T, fitness, rmse = multi_start_icp(
        target, target, normals, starts, max_corr_dist=0.5, fitness_dist=0.1, max_iters=4
    )
    np.testing.assert_array_equal(T, starts)
    assert (fitness == 0).all() and np.isinf(rmse).all()


def test_turned_starts_turn_about_each_axis_by_each_angle():
    T = transform((10.0, -20.0, 5.0), (1.0, 2.0, 3.0))
    pivot = np.array([0.5, -1.0, 2.0])
    axes = np.eye(3)[[2, 0]]
    angles = np.deg2rad([30.0, -60.0])
    starts = turned_starts(T, pivot, axes, angles)
    assert starts.shape == (4, 4, 4)
    for start, (axis, angle) in zip(starts, [(a, g) for a in axes for g in angles]):
        relative = start @ np.linalg.inv(T)
        np.testing.assert_allclose(
            Rotation.from_matrix(relative[:3, :3]).as_rotvec(), axis * angle, atol=1e-12
        )
        np.testing.assert_allclose(relative[:3, :3] @ pivot + relative[:3, 3], pivot, atol=1e-12)


def test_principal_axes_come_largest_spread_first():
    rng = np.random.default_rng(3)
    R = Rotation.from_rotvec([0.3, -0.5, 0.8]).as_matrix()
    points = (rng.normal(size=(5000, 3)) * [0.2, 3.0, 1.0]) @ R.T + [4.0, -2.0, 1.0]
    axes = principal_axes(points)
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
    expected = R[:, [1, 2, 0]].T
    np.testing.assert_allclose(np.abs((axes * expected).sum(axis=1)), 1.0, atol=0.01)
