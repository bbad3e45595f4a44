"""TUM IO, association, Umeyama alignment, ATE and RPE against closed-form cases; plots."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ropnet_core.errors import DatasetError, InputError
from ropnet_ros.trajectory import (
    Trajectory,
    absolute_trajectory_error,
    associate,
    plot_errors,
    plot_trajectories,
    read_tum,
    relative_pose_error,
    rotation_angle_deg,
    umeyama_alignment,
    write_tum,
)


def _pose(
    rotvec: np.ndarray | tuple = (0, 0, 0), translation: tuple | np.ndarray = (0, 0, 0)
) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(np.asarray(rotvec, dtype=float)).as_matrix()
    pose[:3, 3] = translation
    return pose


def _random_trajectory(rng: np.random.Generator, count: int) -> Trajectory:
    poses = np.stack([_pose(rng.normal(size=3), rng.normal(size=3) * 5) for _ in range(count)])
    stamps = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(1, 10**8, size=count))
    return Trajectory(stamps, poses)


def _chain(steps: list[np.ndarray]) -> np.ndarray:
    poses = [np.eye(4)]
    for step in steps:
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def _stamps(count: int) -> np.ndarray:
    return np.arange(count, dtype=np.int64) * 100_000_000


def test_tum_round_trip_keeps_nanoseconds_and_poses(tmp_path):
    trajectory = _random_trajectory(np.random.default_rng(0), 20)
    path = tmp_path / 'poses.tum'
    write_tum(path, trajectory)
    lines = path.read_text().splitlines()
    assert lines[0].startswith('#') and len(lines) == 21
    assert len(lines[1].split()) == 8
    loaded = read_tum(path)
    np.testing.assert_array_equal(loaded.stamps_ns, trajectory.stamps_ns)
    np.testing.assert_allclose(loaded.poses, trajectory.poses, atol=1e-8)


def test_tum_quaternion_convention_is_xyzw(tmp_path):
    path = tmp_path / 'one.tum'
    half = math.sqrt(0.5)
    path.write_text(f'# comment\n\n1.5 1 2 3 0 0 {half} {half}\n')
    loaded = read_tum(path)
    assert loaded.stamps_ns.tolist() == [1_500_000_000]
    np.testing.assert_allclose(loaded.poses[0], _pose((0, 0, math.pi / 2), (1, 2, 3)), atol=1e-12)


@pytest.mark.parametrize(
    ('text', 'match'),
    [
        ('0.1 1 2 3 0 0 0\n', 'expected 8 columns'),
        ('0.1 1 2 3 0 0 0 x\n', 'not a TUM pose line'),
        ('0.1 1 2 3 0 0 0 0\n', 'zero quaternion'),
        ('0.2 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0 1\n', 'strictly increasing'),
    ],
)
def test_read_tum_rejects_bad_lines(tmp_path, text, match):
    path = tmp_path / 'bad.tum'
    path.write_text(text)
    with pytest.raises(DatasetError, match=match):
        read_tum(path)


def test_read_tum_missing_file(tmp_path):
    with pytest.raises(DatasetError, match='cannot read'):
        read_tum(tmp_path / 'missing.tum')


def test_trajectory_validates_shapes_and_order():
    with pytest.raises(InputError, match='poses must be'):
        Trajectory(np.arange(3), np.zeros((2, 4, 4)))
    with pytest.raises(InputError, match='strictly increasing'):
        Trajectory(np.array([0, 0]), np.tile(np.eye(4), (2, 1, 1)))


def test_associate_nearest_unique_and_within_tolerance():
    reference = Trajectory(_stamps(5), np.tile(np.eye(4), (5, 1, 1)))
    estimate_stamps = np.array([3_000_000, 98_000_000, 101_000_000, 250_000_000, 400_000_000])
    estimate = Trajectory(estimate_stamps, np.tile(np.eye(4), (5, 1, 1)))
    index_estimate, index_reference = associate(estimate, reference, max_difference_ns=10_000_000)
    # 98 ms and 101 ms both want reference 100 ms: the nearer (101 ms) keeps it; 250 ms is 50 ms
    # away from everything and is dropped.
    assert index_estimate.tolist() == [0, 2, 4]
    assert index_reference.tolist() == [0, 1, 4]


def test_umeyama_recovers_a_similarity_and_never_reflects():
    rng = np.random.default_rng(1)
    source = rng.normal(size=(50, 3))
    rotation = Rotation.from_rotvec([0.3, -1.2, 0.7]).as_matrix()
    target = 2.5 * source @ rotation.T + np.array([1.0, -2.0, 3.0])
    r_est, t_est, s_est = umeyama_alignment(source, target, with_scale=True)
    np.testing.assert_allclose(r_est, rotation, atol=1e-10)
    np.testing.assert_allclose(t_est, [1.0, -2.0, 3.0], atol=1e-10)
    assert s_est == pytest.approx(2.5)
    mirrored = source * np.array([1.0, 1.0, -1.0])
    r_mirror, _, _ = umeyama_alignment(source, mirrored)
    assert np.linalg.det(r_mirror) == pytest.approx(1.0)


def test_umeyama_rejects_mismatched_input():
    with pytest.raises(InputError, match='need two'):
        umeyama_alignment(np.zeros((3, 3)), np.zeros((4, 3)))


def test_ate_is_zero_for_a_rigidly_moved_estimate_and_the_offset_without_alignment():
    reference = _random_trajectory(np.random.default_rng(2), 30)
    world_change = _pose((0.4, 0.1, -2.0), (10.0, -5.0, 1.0))
    moved = Trajectory(reference.stamps_ns, world_change @ reference.poses)
    ate = absolute_trajectory_error(moved, reference)
    assert ate.stats.rmse < 1e-9
    np.testing.assert_allclose(ate.T_reference_estimate, np.linalg.inv(world_change), atol=1e-9)
    np.testing.assert_allclose(ate.aligned.poses, reference.poses, atol=1e-9)

    shifted = reference.poses.copy()
    shifted[:, :3, 3] += np.array([0.3, 0.0, 0.4])
    unaligned = absolute_trajectory_error(
        Trajectory(reference.stamps_ns, shifted), reference, align=False
    )
    np.testing.assert_allclose(unaligned.errors_m, 0.5)
    assert unaligned.stats.rmse == pytest.approx(0.5)


def test_ate_of_a_scaled_square_is_the_closed_form():
    corners = np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
    reference_poses = np.tile(np.eye(4), (4, 1, 1))
    reference_poses[:, :3, 3] = corners
    estimate_poses = reference_poses.copy()
    estimate_poses[:, :3, 3] = 1.2 * corners + np.array([5.0, 0.0, 0.0])
    reference = Trajectory(_stamps(4), reference_poses)
    estimate = Trajectory(_stamps(4), estimate_poses)
    rigid = absolute_trajectory_error(estimate, reference)
    # Rigid alignment centres the squares; every corner is then 0.2 * sqrt(2) off.
    np.testing.assert_allclose(rigid.errors_m, 0.2 * math.sqrt(2), atol=1e-12)
    similarity = absolute_trajectory_error(estimate, reference, with_scale=True)
    assert similarity.scale == pytest.approx(1 / 1.2)
    assert similarity.stats.max < 1e-12


def test_rpe_closed_form_translation_and_rotation_drift():
    count = 6
    reference = Trajectory(
        _stamps(count), _chain([_pose((0, 0, math.radians(10)), (1, 0, 0))] * (count - 1))
    )
    longer = Trajectory(
        _stamps(count), _chain([_pose((0, 0, math.radians(10)), (1.1, 0, 0))] * (count - 1))
    )
    rpe = relative_pose_error(longer, reference)
    assert rpe.translation_errors_m.shape == (count - 1,)
    np.testing.assert_allclose(rpe.translation_errors_m, 0.1, atol=1e-12)
    np.testing.assert_allclose(rpe.rotation_errors_deg, 0.0, atol=1e-9)
    np.testing.assert_array_equal(rpe.stamps_ns, reference.stamps_ns[1:])

    turning = Trajectory(
        _stamps(count), _chain([_pose((0, 0, math.radians(12)), (1, 0, 0))] * (count - 1))
    )
    rpe = relative_pose_error(turning, reference)
    np.testing.assert_allclose(rpe.rotation_errors_deg, 2.0, atol=1e-9)
    np.testing.assert_allclose(rpe.translation_errors_m, 0.0, atol=1e-12)

    pairs_of_two = relative_pose_error(turning, reference, delta=2)
    assert pairs_of_two.rotation_errors_deg.shape == (count - 2,)
    np.testing.assert_allclose(pairs_of_two.rotation_errors_deg, 4.0, atol=1e-9)


def test_rpe_ignores_the_world_frame():
    reference = _random_trajectory(np.random.default_rng(3), 10)
    moved = Trajectory(reference.stamps_ns, _pose((1.0, 2.0, 0.5), (3, 4, 5)) @ reference.poses)
    rpe = relative_pose_error(moved, reference)
    assert rpe.translation.max < 1e-9 and rpe.rotation.max < 1e-6


def test_metrics_require_associated_trajectories():
    reference = _random_trajectory(np.random.default_rng(4), 5)
    with pytest.raises(InputError, match='associated first'):
        relative_pose_error(reference.subset(np.arange(4)), reference)
    with pytest.raises(InputError, match='delta must be'):
        relative_pose_error(reference, reference, delta=0)


def test_rotation_angle_deg_near_zero_and_half_turn():
    angles = np.array([1e-7, 30.0, 179.999, 180.0])
    rotations = Rotation.from_rotvec(np.radians(angles)[:, None] * np.array([[0.0, 0.6, 0.8]]))
    np.testing.assert_allclose(rotation_angle_deg(rotations.as_matrix()), angles, atol=1e-6)


def test_plots_are_written_as_png(tmp_path):
    reference = _random_trajectory(np.random.default_rng(5), 12)
    ate = absolute_trajectory_error(reference, reference)
    rpe = relative_pose_error(reference, reference)
    plot_trajectories(tmp_path / 'trajectory.png', ate.aligned, reference, title='t')
    plot_errors(tmp_path / 'errors.png', ate, rpe)
    for name in ('trajectory.png', 'errors.png'):
        data = (tmp_path / name).read_bytes()
        assert data.startswith(b'\x89PNG') and len(data) > 5000
