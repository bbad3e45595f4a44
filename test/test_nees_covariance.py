"""The calibrated relative covariance: residual scale and floor of ``relative_covariance``."""

from __future__ import annotations

import numpy as np
from icp_double import Registration, make_transform

from ropnet_ros.odometry import adjoint
from ropnet_ros.odometry_covariance import FLOOR_RATIO, RESIDUAL_SCALE, relative_covariance


def registration(T: np.ndarray, information: np.ndarray, rmse: float) -> Registration:
    result = Registration(
        T_target_source=T,
        overlap_score=np.ones(4, np.float32),
        representative_idx=np.arange(2),
        fitness=0.9,
        inlier_rmse=rmse,
    )
    result.information = information
    return result


def plane_points_information(count: int, arm_m: float) -> np.ndarray:
    """Point-to-plane ``J^T J`` of ``count`` points on the six faces of a cube of half-size
    ``arm_m`` around the origin (every direction constrained)."""
    rng = np.random.default_rng(0)
    rows = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            p = rng.uniform(-arm_m, arm_m, (count // 6, 3))
            p[:, axis] = sign * arm_m
            rows.append(np.c_[np.tile(n, (len(p), 1)), np.cross(p, n)])
    J = np.vstack(rows)
    return J.T @ J


def test_without_scale_and_floor_it_is_the_residual_scaled_inverse_information() -> None:
    T = make_transform((0, 0, 20), (0.5, 0.2, 0.0))
    A = np.random.default_rng(1).normal(size=(6, 6))
    information = A @ A.T + 6 * np.eye(6)
    plain = relative_covariance(registration(T, information, 0.02), 1.0, 1.0, 0.0)
    Ad_inv = adjoint(np.linalg.inv(T))
    expected = 0.02**2 * Ad_inv @ np.linalg.inv(information) @ Ad_inv.T
    np.testing.assert_allclose(plain, expected, rtol=1e-9)
    scaled = relative_covariance(registration(T, information, 0.02), 1.0, RESIDUAL_SCALE, 0.0)
    np.testing.assert_allclose(scaled, RESIDUAL_SCALE * expected, rtol=1e-9)


def test_many_correspondences_do_not_shrink_it_below_the_floor() -> None:
    rmse, arm = 0.05, 2.0
    floor_translation = (FLOOR_RATIO * rmse) ** 2
    variances = []
    for count in (600, 60_000, 6_000_000):
        # Scaling J^T J stands in for more points of the same geometry.
        information = plane_points_information(600, arm) * (count / 600)
        covariance = relative_covariance(registration(np.eye(4), information, rmse))
        variances.append(np.diag(covariance))
    variances = np.array(variances)
    assert (np.diff(variances, axis=0) < 0).all()  # more points: smaller, down to the floor
    np.testing.assert_allclose(variances[-1, :3], floor_translation, rtol=1e-3)
    # The floor's rotation variance is the translation's over the squared arm (RMS |p x n|).
    information = plane_points_information(600, arm)
    right_arm_sq = np.trace(information[3:, 3:]) / np.trace(information[:3, :3])
    np.testing.assert_allclose(variances[-1, 3:], floor_translation / right_arm_sq, rtol=1e-3)


def test_the_covariance_scale_multiplies_everything() -> None:
    information = plane_points_information(600, 1.0)
    one = relative_covariance(registration(np.eye(4), information, 0.03))
    three = relative_covariance(registration(np.eye(4), information, 0.03), 3.0)
    np.testing.assert_allclose(three, 3.0 * one, rtol=1e-12)
