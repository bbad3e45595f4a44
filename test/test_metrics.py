"""Tests of ropnet_core.metrics on hand-computed examples and scipy references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from ropnet_core.errors import InputError
from ropnet_core.geometry import euler_to_rotmat, se3_compose, se3_from_rt, se3_inverse
from ropnet_core.metrics import (
    RegistrationErrors,
    overlap_precision_recall,
    overlap_roc_auc,
    registration_errors,
    rotation_error_about_axis,
    summarise,
)


def transform(angles_xyz_deg: list[float], t: list[float]) -> torch.Tensor:
    """(1, 4, 4) float64 transform from extrinsic xyz Euler angles and a translation."""
    R = euler_to_rotmat(torch.tensor([angles_xyz_deg], dtype=torch.float64))
    return se3_from_rt(R, torch.tensor([t], dtype=torch.float64))


def errors_of(error_r_deg: list[float]) -> RegistrationErrors:
    values = torch.tensor(error_r_deg, dtype=torch.float64)
    return RegistrationErrors(values, values / 100, values / 2, values / 200)


def test_hand_computed_errors() -> None:
    T_gt = transform([0.0, 0.0, 30.0], [1.0, 2.0, 3.0])
    # 10 deg more about z, and 0.1 along the ground truth's own x axis.
    T_residual = transform([0.0, 0.0, 10.0], [0.1, 0.0, 0.0])
    T_pred = se3_compose(T_gt, T_residual)
    errors = registration_errors(T_pred, T_gt)
    np.testing.assert_allclose(errors.error_r_deg.numpy(), [10.0], atol=1e-9)
    np.testing.assert_allclose(errors.error_t.numpy(), [0.1], atol=1e-12)
    np.testing.assert_allclose(errors.mae_r_deg.numpy(), [10.0 / 3], atol=1e-9)
    # t_pred - t_gt = R_gt (0.1, 0, 0) = 0.1 (cos 30, sin 30, 0).
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    np.testing.assert_allclose(errors.mae_t.numpy(), [0.1 * (c + s) / 3], atol=1e-12)


def test_identical_transforms_give_zero_errors() -> None:
    R = torch.tensor(Rotation.random(16, random_state=0).as_matrix())
    T = se3_from_rt(R, torch.randn(16, 3, dtype=torch.float64))
    errors = registration_errors(T, T.clone())
    for name in ('error_r_deg', 'error_t', 'mae_r_deg', 'mae_t'):
        value = getattr(errors, name)
        assert value.shape == (16,) and value.dtype == torch.float64
        np.testing.assert_allclose(value.numpy(), 0.0, atol=1e-5)
    # float32 rounding leaves R slightly non-orthonormal: a floor of a few 0.01 deg.
    errors32 = registration_errors(T.float(), T.float())
    assert errors32.error_r_deg.dtype == torch.float64
    assert errors32.error_r_deg.max() < 0.05
    np.testing.assert_allclose(errors32.error_t.numpy(), 0.0, atol=1e-6)


def test_errors_agree_with_scipy_and_inverse_composition() -> None:
    rng = np.random.default_rng(1)
    rot_gt, rot_pred = Rotation.random(32, random_state=2), Rotation.random(32, random_state=3)
    T_gt = se3_from_rt(torch.tensor(rot_gt.as_matrix()), torch.tensor(rng.normal(size=(32, 3))))
    T_pred = se3_from_rt(
        torch.tensor(rot_pred.as_matrix()), torch.tensor(rng.normal(size=(32, 3)))
    )
    errors = registration_errors(T_pred, T_gt)
    np.testing.assert_allclose(
        errors.error_r_deg.numpy(),
        np.degrees((rot_gt.inv() * rot_pred).magnitude()),
        atol=1e-6,
    )
    residual = se3_compose(se3_inverse(T_gt), T_pred)
    np.testing.assert_allclose(errors.error_t.numpy(), residual[:, :3, 3].norm(dim=-1).numpy())
    euler_diff = rot_pred.as_euler('xyz', degrees=True) - rot_gt.as_euler('xyz', degrees=True)
    euler_diff = (euler_diff + 180) % 360 - 180
    np.testing.assert_allclose(errors.mae_r_deg.numpy(), np.abs(euler_diff).mean(1), atol=1e-6)


def test_half_turn_and_euler_wrap_around() -> None:
    T_gt = transform([0.0, 0.0, 179.0], [0.0, 0.0, 0.0])
    T_pred = transform([0.0, 0.0, -179.0], [0.0, 0.0, 0.0])
    errors = registration_errors(T_pred, T_gt)
    np.testing.assert_allclose(errors.error_r_deg.numpy(), [2.0], atol=1e-6)
    np.testing.assert_allclose(errors.mae_r_deg.numpy(), [2.0 / 3], atol=1e-6)
    half_turn = registration_errors(
        transform([180.0, 0.0, 0.0], [0, 0, 0]), transform([0.0, 0.0, 0.0], [0, 0, 0])
    )
    assert torch.isfinite(half_turn.error_r_deg).all()
    np.testing.assert_allclose(half_turn.error_r_deg.numpy(), [180.0], atol=1e-5)


def test_registration_errors_shape_errors() -> None:
    with pytest.raises(InputError, match=r'T_pred must have shape \(B, 4, 4\)'):
        registration_errors(torch.eye(4), torch.eye(4)[None])
    with pytest.raises(InputError, match=r'T_gt must have shape \(B, 4, 4\) with B=2'):
        registration_errors(torch.eye(4).expand(2, 4, 4), torch.eye(4)[None])
    with pytest.raises(InputError, match='must be a torch.Tensor'):
        registration_errors(np.eye(4)[None], torch.eye(4)[None])  # type: ignore[arg-type]


def batch_of(rotations: np.ndarray) -> torch.Tensor:
    """(B, 4, 4) float64 transforms with these (B, 3, 3) rotations and zero translation."""
    T = np.tile(np.eye(4), (len(rotations), 1, 1))
    T[:, :3, :3] = rotations
    return torch.from_numpy(T)


def test_rotation_error_about_axis_ignores_turns_about_the_axis_only() -> None:
    R_gt = Rotation.random(4, random_state=3)
    about_y = Rotation.from_rotvec([[0.0, np.deg2rad(a), 0.0] for a in (0.0, 30.0, 90.0, 179.0)])
    # A turn about the target frame's +y after the ground truth is invisible on a shape of
    # revolution about +y.
    axial = rotation_error_about_axis(
        batch_of((about_y * R_gt).as_matrix()), batch_of(R_gt.as_matrix())
    )
    assert axial.numpy() == pytest.approx(np.zeros(4), abs=1e-5)
    # A turn about a perpendicular axis is not, and is all that is left of a combined one.
    tilt = Rotation.from_rotvec([np.deg2rad(12.0), 0.0, 0.0])
    mixed = rotation_error_about_axis(
        batch_of((tilt * about_y * R_gt).as_matrix()), batch_of(R_gt.as_matrix())
    )
    plain = registration_errors(
        batch_of((tilt * about_y * R_gt).as_matrix()), batch_of(R_gt.as_matrix())
    ).error_r_deg
    assert mixed.numpy() == pytest.approx(np.full(4, 12.0), abs=1e-4)
    assert (plain[1:] > mixed[1:] + 10.0).all()


def test_rotation_error_about_axis_is_the_minimum_over_turns() -> None:
    R_pred = Rotation.random(20, random_state=1).as_matrix()
    R_gt = Rotation.random(20, random_state=2).as_matrix()
    axis = np.array([0.3, 1.0, -0.2])
    closed_form = rotation_error_about_axis(
        batch_of(R_pred), batch_of(R_gt), torch.from_numpy(axis)
    ).numpy()
    turns = Rotation.from_rotvec(
        np.outer(np.deg2rad(np.arange(0.0, 360.0, 0.02)), axis / np.linalg.norm(axis))
    ).as_matrix()
    for i in range(20):
        residual = np.einsum('kji,jl->kil', turns @ R_gt[i], R_pred[i])
        cos = np.clip((np.trace(residual, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
        assert closed_form[i] == pytest.approx(np.degrees(np.arccos(cos)).min(), abs=1e-3)
    with pytest.raises(InputError, match='non-zero 3-vector'):
        rotation_error_about_axis(batch_of(R_pred), batch_of(R_gt), torch.zeros(3))


def test_summarise_values_and_batches() -> None:
    summary = summarise(errors_of([0.5, 2.0, 10.0, 0.9]))
    assert set(summary) == {
        'error_r_mean',
        'error_r_median',
        'error_t_mean',
        'error_t_median',
        'mae_r_mean',
        'mae_t_mean',
        'recall_1deg',
        'recall_5deg',
        'count',
    }
    assert summary['count'] == 4
    assert summary['error_r_mean'] == pytest.approx(13.4 / 4)
    assert summary['error_r_median'] == pytest.approx(1.45)
    assert summary['error_t_median'] == pytest.approx(0.0145)
    assert summary['mae_r_mean'] == pytest.approx(13.4 / 8)
    assert summary['mae_t_mean'] == pytest.approx(13.4 / 800)
    assert summary['recall_1deg'] == pytest.approx(0.5)
    assert summary['recall_5deg'] == pytest.approx(0.75)
    batched = summarise([errors_of([0.5, 2.0]), errors_of([10.0, 0.9])])
    assert batched == pytest.approx(summary)


def test_summarise_rejects_empty_and_wrong_types() -> None:
    with pytest.raises(InputError, match='zero registration pairs'):
        summarise([])
    with pytest.raises(InputError, match='zero registration pairs'):
        summarise(errors_of([]))
    with pytest.raises(InputError, match='must be a RegistrationErrors'):
        summarise([{'error_r_deg': 1.0}])  # type: ignore[list-item]


def test_overlap_precision_recall_is_micro_averaged() -> None:
    pred = torch.tensor([[True, True, False, False], [True, False, False, False]])
    gt = torch.tensor([[True, False, True, False], [True, True, False, False]])
    # 2 true positives of 3 predicted and 4 actual (per-row averaging would give 0.75, 0.5).
    precision, recall = overlap_precision_recall(pred, gt)
    assert precision == pytest.approx(2 / 3)
    assert recall == pytest.approx(0.5)


def test_overlap_precision_recall_empty_conventions_and_errors() -> None:
    nothing = torch.zeros(2, 5, dtype=torch.bool)
    everything = torch.ones(2, 5, dtype=torch.bool)
    assert overlap_precision_recall(nothing, everything) == (1.0, 0.0)
    assert overlap_precision_recall(everything, nothing) == (0.0, 1.0)
    assert overlap_precision_recall(nothing, nothing) == (1.0, 1.0)
    with pytest.raises(InputError, match='must be bool'):
        overlap_precision_recall(everything.float(), everything)
    with pytest.raises(InputError, match=r'gt_mask must have shape \(B, N\) with N=5'):
        overlap_precision_recall(everything, torch.ones(2, 6, dtype=torch.bool))


def brute_force_auc(scores: np.ndarray, truth: np.ndarray) -> float:
    """Every (overlapping, other) pair of points: 1 if ordered right, 1/2 if tied."""
    positive, negative = scores[truth], scores[~truth]
    wins = (positive[:, None] > negative[None, :]).sum()
    ties = (positive[:, None] == negative[None, :]).sum()
    return float((wins + 0.5 * ties) / (positive.size * negative.size))


def test_overlap_roc_auc_matches_brute_force_with_ties() -> None:
    rng = np.random.default_rng(0)
    truth = rng.random((4, 50)) < 0.4
    # Rounded scores that lean towards the truth: many ties, an AUC well above 0.5.
    scores = np.round(rng.random((4, 50)) * 0.7 + 0.3 * truth, 1)
    auc = overlap_roc_auc(scores, truth)
    assert auc.pooled == pytest.approx(brute_force_auc(scores.ravel(), truth.ravel()))
    per_pair = [brute_force_auc(scores[i], truth[i]) for i in range(4)]
    assert auc.pair_mean == pytest.approx(np.mean(per_pair))
    assert auc.pairs_scored == 4
    assert 0.6 < auc.pooled < 1.0
    tensors = overlap_roc_auc(torch.from_numpy(scores).float(), torch.from_numpy(truth))
    assert tensors.pooled == pytest.approx(auc.pooled)


def test_overlap_roc_auc_edge_cases() -> None:
    truth = np.array([[True, True, False, False], [True, True, True, True]])
    scores = np.array([[0.9, 0.8, 0.1, 0.2], [0.1, 0.2, 0.3, 0.4]])
    auc = overlap_roc_auc(scores, truth)
    # The second pair holds one class only: pooled over both, out of the per-pair mean.
    assert auc.pair_mean == 1.0 and auc.pairs_scored == 1
    assert auc.pooled == pytest.approx(brute_force_auc(scores.ravel(), truth.ravel()))
    # Constant scores rank nothing: exactly chance; reversed scores: 0.
    assert overlap_roc_auc(np.zeros((1, 4)), truth[:1]).pooled == 0.5
    assert overlap_roc_auc(-scores[:1], truth[:1]).pooled == 0.0
    # NaN scores are padding: left out, like points that are not there.
    padded = np.array([[0.9, 0.8, 0.1, 0.2, np.nan, np.nan]])
    padded_truth = np.array([[True, True, False, False, True, False]])
    assert overlap_roc_auc(padded, padded_truth).pooled == 1.0
    single = overlap_roc_auc(np.ones((1, 3)), np.ones((1, 3), bool))
    assert np.isnan(single.pooled) and np.isnan(single.pair_mean) and single.pairs_scored == 0
    # Pairs of different sizes as a list.
    ragged = overlap_roc_auc([scores[0], scores[0][:3]], [truth[0], truth[0][:3]])
    assert ragged.pair_mean == 1.0 and ragged.pairs_scored == 2
    with pytest.raises(InputError, match='must be bool'):
        overlap_roc_auc(scores, truth.astype(int))
    with pytest.raises(InputError, match='4 scores for 3 labels'):
        overlap_roc_auc(scores[:1], truth[:1, :3])
    with pytest.raises(InputError, match='at least one pair'):
        overlap_roc_auc(np.zeros((0, 4)), np.zeros((0, 4), bool))
