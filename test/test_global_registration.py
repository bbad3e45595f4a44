"""Tests of ropnet_core.global_registration: FPFH descriptors, matching and FGR."""

from __future__ import annotations

import numpy as np
import pytest
from icp_double import make_transform as transform
from synthetic_scenes import errors

from ropnet_core.data.procedural import generate_shape
from ropnet_core.errors import InputError
from ropnet_core.global_registration import (
    FPFH_BINS,
    descriptor_matches,
    fast_global_registration,
    feature_matches,
    fpfh_features,
    tuple_test,
)

RADIUS = 0.25


@pytest.fixture(scope='module')
def shape() -> tuple[np.ndarray, np.ndarray]:
    """(points (1024, 3), normals) of a procedural chair in the unit sphere."""
    return generate_shape('chair', 3, 1024)


def moved(points: np.ndarray, normals: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return points @ T[:3, :3].T + T[:3, 3], normals @ T[:3, :3].T


def test_fpfh_is_invariant_to_rigid_motion(shape):
    points, normals = shape
    T = transform((70.0, -40.0, 120.0), (3.0, -2.0, 0.5))
    features, valid = fpfh_features(points, normals, RADIUS, 100)
    features_moved, valid_moved = fpfh_features(*moved(points, normals, T), RADIUS, 100)
    assert features.shape == (1024, 3 * FPFH_BINS) and valid.all()
    np.testing.assert_array_equal(valid, valid_moved)
    np.testing.assert_allclose(features, features_moved, atol=1e-9)
    # Each of the three histograms sums to 1; the shape's points are not all alike.
    np.testing.assert_allclose(features.reshape(-1, 3, FPFH_BINS).sum(axis=2), 1.0)
    assert np.linalg.norm(features - features.mean(axis=0), axis=1).mean() > 0.1


def test_a_point_without_neighbours_has_no_feature(shape):
    points, normals = shape
    lonely = np.vstack([points, [10.0, 10.0, 10.0]])
    features, valid = fpfh_features(lonely, np.vstack([normals, [0.0, 0.0, 1.0]]), RADIUS, 100)
    assert valid[:-1].all() and not valid[-1]
    assert not features[-1].any()


@pytest.mark.parametrize(
    'args, message',
    [
        ((np.zeros((5, 2)), np.zeros((5, 2)), 0.1, 10), r'\(N, 3\)'),
        ((np.zeros((5, 3)), np.zeros((4, 3)), 0.1, 10), r'\(N, 3\)'),
        ((np.zeros((5, 3)), np.zeros((5, 3)), 0.0, 10), 'radius'),
        ((np.zeros((5, 3)), np.zeros((5, 3)), 0.1, 0), 'max_neighbors'),
    ],
)
def test_fpfh_rejects_bad_input(args, message):
    with pytest.raises(InputError, match=message):
        fpfh_features(*args)


@pytest.fixture(scope='module')
def other_scan(shape):
    """The same chair sampled anew (1500 points), with N(0, 0.005) noise, turned and moved:
    (points, normals, T that maps ``shape`` onto it)."""
    points, normals = generate_shape('chair', 3, 1500)
    points = points + np.random.default_rng(0).normal(0.0, 0.005, points.shape)
    T = transform((0.0, 90.0, 30.0), (1.0, 0.0, 0.0))
    return (*moved(points, normals, T), T)


@pytest.mark.parametrize('mutual', [False, True])
def test_matches_of_another_scan_are_often_right_and_fgr_uses_them(shape, other_scan, mutual):
    points, normals = shape
    target, target_normals, T = other_scan
    source_features, source_valid = fpfh_features(points, normals, RADIUS, 100)
    target_features, target_valid = fpfh_features(target, target_normals, RADIUS, 100)
    matches = feature_matches(
        source_features,
        target_features,
        points,
        target,
        source_valid=source_valid,
        target_valid=target_valid,
        mutual=mutual,
    )
    truth = points[matches[:, 0]] @ T[:3, :3].T + T[:3, 3]
    right = np.linalg.norm(truth - target[matches[:, 1]], axis=1) < 0.1
    assert len(matches) > 100 and right.mean() > 0.25  # about 0.38 either way
    estimate = fast_global_registration(points, target, matches, max_corr_dist=0.05)
    assert errors(estimate, T)[0] < 2.0


def test_descriptor_matches_are_the_nearest_both_ways_and_flag_the_mutual_ones():
    rng = np.random.default_rng(2)
    source, target = rng.random((1500, 33)), rng.random((1200, 33))
    source_valid, target_valid = rng.random(1500) > 0.1, rng.random(1200) > 0.1
    matches, mutual = descriptor_matches(
        source, target, source_valid=source_valid, target_valid=target_valid
    )
    s_ids, t_ids = np.flatnonzero(source_valid), np.flatnonzero(target_valid)
    d2 = ((source[s_ids, None, :] - target[None, t_ids, :]) ** 2).sum(axis=2)
    forward = {(s, t_ids[j]) for s, j in zip(s_ids, d2.argmin(axis=1))}
    backward = {(s_ids[i], t) for t, i in zip(t_ids, d2.argmin(axis=0))}
    assert {tuple(m) for m in matches} == forward | backward
    assert {tuple(m) for m in matches[mutual]} == forward & backward
    assert np.array_equal(matches, np.unique(matches, axis=0))  # sorted, no duplicates


def test_the_tuple_test_keeps_consistent_matches():
    rng = np.random.default_rng(3)
    points = rng.uniform(-1.0, 1.0, (300, 3))
    T = transform((30.0, 10.0, -50.0), (0.5, 0.0, 1.0))
    moved_points = points @ T[:3, :3].T + T[:3, 3]
    right = np.c_[np.arange(100), np.arange(100)]
    wrong = np.c_[rng.integers(0, 300, 400), rng.integers(0, 300, 400)]
    kept = tuple_test(np.concatenate([right, wrong]), points, moved_points, tuple_scale=0.95)
    is_right = kept[:, 0] == kept[:, 1]
    # The right ones stay; many wrong triples pass by chance (the test is a coarse filter,
    # FGR's robust kernel does the rest), but fewer than right ones.
    assert is_right.sum() >= 95 and is_right.mean() > 0.3
    assert len(tuple_test(right[:2], points, moved_points)) == 2  # too few to test


def test_fgr_recovers_a_large_motion_despite_outliers():
    rng = np.random.default_rng(1)
    source = rng.uniform(-1.0, 1.0, (400, 3))
    T = transform((150.0, -60.0, 45.0), (4.0, -1.0, 2.0))
    target = source @ T[:3, :3].T + T[:3, 3] + rng.normal(0.0, 0.002, source.shape)
    inliers = np.arange(160)
    matches = np.concatenate(
        [
            np.c_[inliers, inliers],  # 40 % right, 60 % random
            np.c_[rng.integers(0, 400, 240), rng.integers(0, 400, 240)],
        ]
    )
    estimate = fast_global_registration(source, target, matches, max_corr_dist=0.02)
    rotation, translation = errors(estimate, T)
    assert rotation < 0.5 and translation < 0.01
    np.testing.assert_allclose(estimate[:3, :3].T @ estimate[:3, :3], np.eye(3), atol=1e-9)


def test_fgr_without_enough_matches_is_the_identity_and_bad_input_is_refused():
    points = np.zeros((4, 3))
    np.testing.assert_array_equal(
        fast_global_registration(points, points, np.zeros((2, 2), int), max_corr_dist=0.1),
        np.eye(4),
    )
    assert feature_matches(np.zeros((0, 33)), np.zeros((5, 33)), points, points).shape == (0, 2)
    with pytest.raises(InputError, match=r'\(C, 2\)'):
        fast_global_registration(points, points, np.zeros(3, int), max_corr_dist=0.1)
    with pytest.raises(InputError, match='max_corr_dist'):
        fast_global_registration(points, points, np.zeros((3, 2), int), max_corr_dist=0.0)


def test_degenerate_input_gives_finite_rigid_results():
    # Points on a line: normals along the line have no Darboux frame, and matches cannot
    # constrain the rotation about the line; nothing may come out NaN.
    line = np.c_[np.linspace(0.0, 1.0, 200), np.zeros(200), np.zeros(200)]
    features, valid = fpfh_features(line, np.tile([1.0, 0.0, 0.0], (200, 1)), RADIUS, 50)
    assert np.isfinite(features).all() and not valid.any()
    matches = np.c_[np.arange(200), np.arange(200)]
    estimate = fast_global_registration(line, line + [0.0, 0.5, 0.0], matches, max_corr_dist=0.01)
    assert np.isfinite(estimate).all()
    np.testing.assert_allclose(estimate[:3, :3].T @ estimate[:3, :3], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(
        estimate[:3, :3] @ line.T + estimate[:3, 3:4], (line + [0.0, 0.5, 0.0]).T, atol=1e-6
    )
