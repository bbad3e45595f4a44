"""Covariances from the registration's information matrix: tracker and published messages."""

from __future__ import annotations

import numpy as np
import pytest
from icp_double import Registration, ScriptedRegistrar, make_transform
from prior_icp_double import point_to_point_information

from ropnet_ros.messages import published_pose_covariance, published_twist_covariance, se3_log
from ropnet_ros.odometry import (
    FrameTracker,
    TrackerConfig,
    TrackStatus,
    adjoint,
    relative_covariance,
)
from ropnet_ros.odometry_covariance import FLOOR_RATIO, RESIDUAL_SCALE

SECOND_NS = 1_000_000_000


def _exp(xi: np.ndarray) -> np.ndarray:
    from scipy.linalg import expm

    M = np.zeros((4, 4))
    w = xi[3:]
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = xi[:3]
    return expm(M)


def with_information(T: np.ndarray, information: np.ndarray, rmse: float = 0.01) -> Registration:
    registration = Registration(
        T_target_source=T,
        overlap_score=np.ones(4, np.float32),
        representative_idx=np.arange(2),
        fitness=0.9,
        inlier_rmse=rmse,
    )
    registration.information = information
    return registration


def test_adjoint_moves_a_twist_across_a_transform() -> None:
    T = make_transform((10, -20, 30), (1.0, -2.0, 0.5))
    xi = np.array([0.01, -0.02, 0.03, 0.002, 0.001, -0.003])
    np.testing.assert_allclose(T @ _exp(xi) @ np.linalg.inv(T), _exp(adjoint(T) @ xi), atol=1e-12)


def test_relative_covariance_is_the_right_twist_of_the_left_information() -> None:
    T = make_transform((0, 0, 20), (0.5, 0.2, 0.0))
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    left_information = A @ A.T + 6 * np.eye(6)
    registration = with_information(T, left_information, 0.02)
    plain = relative_covariance(registration, residual_scale=1.0, floor_ratio=0.0)
    # A left perturbation delta ~ N(0, sigma^2 inv(I)) is the right one Ad(T^-1) delta.
    Ad_inv = adjoint(np.linalg.inv(T))
    expected = 0.02**2 * Ad_inv @ np.linalg.inv(left_information) @ Ad_inv.T
    np.testing.assert_allclose(plain, expected, rtol=1e-9)
    # The calibrated default: the plain covariance scaled to the plane residual, plus a floor
    # of FLOOR_RATIO * rmse per translation axis and that over the arm per rotation axis.
    right = adjoint(T).T @ left_information @ adjoint(T)
    arm_sq = np.trace(right[3:, 3:]) / np.trace(right[:3, :3])
    floor = FLOOR_RATIO**2 * 0.02**2 * np.diag([1.0, 1.0, 1.0, *(3 * [1.0 / arm_sq])])
    np.testing.assert_allclose(
        relative_covariance(registration), RESIDUAL_SCALE * expected + floor, rtol=1e-9
    )
    assert relative_covariance(with_information(T, np.zeros((6, 6)))) is None
    assert relative_covariance(with_information(T, left_information, float('inf'))) is None


def test_near_singular_information_gives_large_finite_variances() -> None:
    # A plane z = 0 constrains z, roll and pitch only.
    points = np.c_[np.random.default_rng(1).uniform(-5, 5, (500, 2)), np.zeros(500)]
    J = np.c_[np.tile([0.0, 0.0, 1.0], (500, 1)), np.cross(points, [0.0, 0.0, 1.0])]
    covariance = relative_covariance(with_information(np.eye(4), J.T @ J))
    assert np.isfinite(covariance).all()
    variances = np.diag(covariance)
    unconstrained = min(variances[0], variances[1], variances[5])
    assert variances[2] < 1e-5 and unconstrained > 1.0 and unconstrained > 1e6 * variances[2]


def test_tracker_accumulates_the_pose_covariance_and_inflates_predictions() -> None:
    step = make_transform((0, 0, 5), (0.5, 0, 0))
    information = np.diag([1e4, 2e4, 3e4, 1e5, 2e5, 3e5])
    bad = with_information(np.eye(4), np.zeros((6, 6)))
    bad.valid, bad.reason = False, 'scripted'
    registrar = ScriptedRegistrar(
        [with_information(step, information), with_information(step, information), bad]
    )
    tracker = FrameTracker(registrar, TrackerConfig(covariance_scale=2.0))
    first = tracker.process(np.zeros((4, 3)), 0)
    np.testing.assert_array_equal(first.pose_covariance, np.zeros((6, 6)))
    one, two, predicted = (
        tracker.process(np.full((4, 3), float(i)), i * SECOND_NS) for i in (1, 2, 3)
    )
    C = relative_covariance(with_information(step, information), 2.0)
    np.testing.assert_allclose(one.relative_covariance, C)
    np.testing.assert_allclose(one.pose_covariance, C)
    Ad = adjoint(np.linalg.inv(step))
    np.testing.assert_allclose(two.pose_covariance, Ad @ C @ Ad.T + C, rtol=1e-12)
    assert predicted.status is TrackStatus.PREDICTED
    inflation = TrackerConfig().prediction_inflation
    np.testing.assert_allclose(
        predicted.pose_covariance,
        Ad @ two.pose_covariance @ Ad.T + inflation * C,
        rtol=1e-9,
    )
    np.testing.assert_allclose(predicted.relative_covariance, inflation * C, rtol=1e-6)


@pytest.mark.slow
def test_published_covariances_follow_the_base_frame_and_odometry_axes() -> None:
    X = make_transform((0, 90, 0), (0.2, 0.0, 1.0))  # sensor mounted pitched down
    T_odom_sensor = make_transform((0, 0, 30), (2.0, 1.0, 0.0))
    T_odom_base = X @ T_odom_sensor @ np.linalg.inv(X)
    rng = np.random.default_rng(2)
    A = rng.normal(size=(6, 6)) * [0.01, 0.01, 0.01, 0.001, 0.001, 0.001]
    C = A @ A.T
    published = published_pose_covariance(C, T_odom_base, X)
    # Monte Carlo: sample the sensor's right twist, map to the base pose, measure the error
    # in the message's parametrisation (position in odom axes, small rotation about them).
    samples = rng.multivariate_normal(np.zeros(6), C, 20000)
    errors = []
    for xi in samples:
        T_base = X @ T_odom_sensor @ _exp(xi) @ np.linalg.inv(X)
        dR = T_base[:3, :3] @ T_odom_base[:3, :3].T
        errors.append(np.r_[T_base[:3, 3] - T_odom_base[:3, 3], se3_log_rotation(dR)])
    np.testing.assert_allclose(np.cov(np.array(errors).T), published, atol=3e-6, rtol=0.05)
    twist = published_twist_covariance(C, 0.1, X)
    Ad = adjoint(X)
    np.testing.assert_allclose(twist, Ad @ C @ Ad.T / 0.01)


def se3_log_rotation(R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    return se3_log(T)[3:]


def test_point_to_point_information_is_three_j_t_j() -> None:
    p = np.random.default_rng(3).normal(size=(50, 3))
    J = np.zeros((150, 6))
    for i, x in enumerate(p):
        J[3 * i : 3 * i + 3, :3] = np.eye(3)
        J[3 * i : 3 * i + 3, 3:] = -np.array(
            [[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]]
        )
    np.testing.assert_allclose(point_to_point_information(p), 3 * J.T @ J, atol=1e-9)
    with pytest.raises(AssertionError):
        np.testing.assert_allclose(point_to_point_information(p), J.T @ J)


def plane_information(normal: np.ndarray, count: int = 400) -> np.ndarray:
    """Left-twist information of points on planes through the origin with the given normals."""
    rng = np.random.default_rng(4)
    rows = []
    for n in np.atleast_2d(normal):
        n = n / np.linalg.norm(n)
        basis = np.linalg.svd(n[None])[2][1:]
        points = rng.uniform(-3, 3, (count, 2)) @ basis
        rows.append(np.c_[np.tile(n, (count, 1)), np.cross(points, n)])
    J = np.vstack(rows)
    return J.T @ J


def test_degenerate_registration_keeps_its_constrained_directions() -> None:
    """A corridor along x (floor, ceiling, two walls): x is unconstrained. The remapped frame
    takes x from the motion prior and everything else from the registration."""
    step = make_transform((0, 0, 0), (0.5, 0.0, 0.0))
    good = with_information(step, np.eye(6) * 1e2)  # sigma^2 1e-4: 1e-6 per direction
    corridor = plane_information(np.array([[0, 0, 1.0], [0, 1.0, 0]]))
    wrong_x = make_transform((0, 0, 0.5), (0.1, 0.03, -0.02))  # slid along x, small y/z/yaw
    degenerate = with_information(wrong_x, corridor)
    degenerate.valid = False
    degenerate.reason = 'degenerate geometry: the matched surfaces leave a motion unconstrained'
    for remap in (False, True):
        registrar = ScriptedRegistrar([good, degenerate])
        tracker = FrameTracker(registrar, TrackerConfig(remap_degenerate=remap))
        for i in range(2):
            tracker.process(np.full((4, 3), float(i)), i * SECOND_NS)
        result = tracker.process(np.full((4, 3), 2.0), 2 * SECOND_NS)
        if not remap:
            assert result.status is TrackStatus.PREDICTED
            continue
        assert result.status is TrackStatus.OK and result.degenerate_directions == 1
        assert tracker.num_degenerate == 1
        relative = result.T_prev_current
        np.testing.assert_allclose(relative[0, 3], 0.5, atol=0.02)  # x: the prior
        np.testing.assert_allclose(relative[1:3, 3], [0.03, -0.02], atol=0.01)  # registered
        variances = np.diag(result.relative_covariance)
        # x: the prediction's variance (the last motion's, inflated); y: the registration's.
        inflation = TrackerConfig().prediction_inflation
        last_motion = relative_covariance(good)[0, 0]
        np.testing.assert_allclose(variances[0], inflation * last_motion, rtol=0.05)
        assert variances[1] < 1e-6 and np.isfinite(variances).all()


def test_a_degenerate_first_registration_keeps_its_estimate_and_its_doubt() -> None:
    """Before any motion there is no prior to take the corridor's travel from: the first
    registration is kept in every direction, with its own large variance along x (the rest at
    zero variance would fix the travel at zero for every later frame)."""
    corridor = plane_information(np.array([[0, 0, 1.0], [0, 1.0, 0]]))
    slid = make_transform((0, 0, 0.5), (0.3, 0.03, -0.02))
    degenerate = with_information(slid, corridor)
    degenerate.valid = False
    degenerate.reason = 'degenerate geometry: the matched surfaces leave a motion unconstrained'
    tracker = FrameTracker(ScriptedRegistrar([degenerate]), TrackerConfig(remap_degenerate=True))
    tracker.process(np.full((4, 3), 0.0), 0)
    result = tracker.process(np.full((4, 3), 1.0), SECOND_NS)
    assert result.status is TrackStatus.OK and result.degenerate_directions == 1
    np.testing.assert_allclose(result.T_prev_current, slid, atol=1e-9)
    variances = np.diag(result.relative_covariance)
    assert variances[0] > 1e3 * variances[1] and np.isfinite(variances).all()
