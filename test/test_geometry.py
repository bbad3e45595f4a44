"""Tests of ropnet_core.geometry against scipy, brute force and closed forms."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ropnet_core import geometry as geo
from ropnet_core.errors import InputError

SEQS = [''.join(p) for p in itertools.permutations('xyz')]
SEQS += [s.upper() for s in SEQS]
DEVICES = ['cpu'] + (['cuda'] if torch.cuda.is_available() else [])


def random_rotations(n: int, seed: int) -> Rotation:
    return Rotation.random(n, random_state=seed)


def random_transform(batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    R = torch.tensor(random_rotations(batch, seed).as_matrix())
    t = torch.tensor(np.random.default_rng(seed).normal(size=(batch, 3)))
    return R, t


def angle_diff_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a - b + 180.0) % 360.0 - 180.0)


# --------------------------------------------------------------------------------------------
# Rotations


def test_quat_to_rotmat_matches_scipy_and_normalises() -> None:
    rot = random_rotations(100, 0)
    q = torch.tensor(rot.as_quat()) * 3.0
    np.testing.assert_allclose(geo.quat_to_rotmat(q).numpy(), rot.as_matrix(), atol=1e-12)


def test_rotmat_to_quat_matches_scipy_with_nonnegative_w() -> None:
    # Include half turns (w = 0) and tiny rotations, where naive formulas break down.
    rot = Rotation.concatenate(
        [
            random_rotations(100, 1),
            Rotation.from_rotvec(
                [[math.pi, 0, 0], [0, math.pi, 0], [0, 0, math.pi], [1e-9, 0, 0], [0, 0, 0]]
            ),
        ]
    )
    q = geo.rotmat_to_quat(torch.tensor(rot.as_matrix())).numpy()
    expected = rot.as_quat()
    expected[expected[:, 3] < 0] *= -1
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    # q and -q are the same rotation; compare up to that sign where w = 0.
    sign = np.sign(np.sum(q * expected, axis=1, keepdims=True))
    np.testing.assert_allclose(q, sign * expected, atol=1e-9)
    np.testing.assert_allclose(
        geo.quat_to_rotmat(torch.tensor(q)).numpy(), rot.as_matrix(), atol=1e-12
    )


def test_scale_rotation_scales_the_angle_about_the_same_axis() -> None:
    rotvec = np.array([[0.3, -0.2, 0.5], [0.0, 0.0, 2.5], [1e-10, 0.0, 0.0], [0.0, 0.0, 0.0]])
    R = torch.tensor(Rotation.from_rotvec(rotvec).as_matrix())
    for factor in (0.0, 0.25, 1.0):
        expected = Rotation.from_rotvec(factor * rotvec).as_matrix()
        np.testing.assert_allclose(geo.scale_rotation(R, factor).numpy(), expected, atol=1e-9)
    per_pair = torch.tensor([0.5, 0.1, 1.0, 0.3], dtype=torch.float64)
    expected = Rotation.from_rotvec(per_pair.numpy()[:, None] * rotvec).as_matrix()
    np.testing.assert_allclose(geo.scale_rotation(R, per_pair).numpy(), expected, atol=1e-9)


@pytest.mark.parametrize('seq', SEQS)
def test_euler_agrees_with_scipy(seq: str) -> None:
    rot = random_rotations(100, 2)
    angles = rot.as_euler(seq, degrees=True)
    R = geo.euler_to_rotmat(torch.tensor(angles), seq)
    np.testing.assert_allclose(R.numpy(), rot.as_matrix(), atol=1e-12)
    ours = geo.rotmat_to_euler(torch.tensor(rot.as_matrix()), seq).numpy()
    np.testing.assert_allclose(angle_diff_deg(ours, angles), 0.0, atol=1e-9)
    assert np.abs(ours[:, 1]).max() <= 90.0


@pytest.mark.parametrize('seq', ['xyz', 'ZYX', 'yzx', 'XZY'])
def test_euler_gimbal_lock_matches_scipy(seq: str) -> None:
    rot = Rotation.from_euler(seq, [[30, 90, 20], [-10, -90, 70]], degrees=True)
    with pytest.warns(UserWarning, match='Gimbal lock'):
        expected = rot.as_euler(seq, degrees=True)
    ours = geo.rotmat_to_euler(torch.tensor(rot.as_matrix()), seq)
    np.testing.assert_allclose(angle_diff_deg(ours.numpy(), expected), 0.0, atol=1e-6)
    np.testing.assert_allclose(geo.euler_to_rotmat(ours, seq).numpy(), rot.as_matrix(), atol=1e-9)


def test_euler_float32_round_trip() -> None:
    angles = torch.tensor([[10.0, -20.0, 30.0], [-170.0, 45.0, 179.0]])
    back = geo.rotmat_to_euler(geo.euler_to_rotmat(angles))
    assert back.dtype == torch.float32
    torch.testing.assert_close(back, angles, atol=1e-3, rtol=0)


@pytest.mark.parametrize('seq', ['xyx', 'xy', 'xYz', 'abc', 3])
def test_euler_rejects_bad_sequences(seq: object) -> None:
    with pytest.raises(InputError, match='seq must be three distinct axes'):
        geo.euler_to_rotmat(torch.zeros(1, 3), seq)  # type: ignore[arg-type]
    with pytest.raises(InputError, match='seq must be three distinct axes'):
        geo.rotmat_to_euler(torch.eye(3)[None], seq)  # type: ignore[arg-type]


def test_rotation_shape_errors() -> None:
    with pytest.raises(InputError, match=r'q must have shape \(B, 4\)'):
        geo.quat_to_rotmat(torch.zeros(4))
    with pytest.raises(InputError, match=r'R must have shape \(B, 3, 3\)'):
        geo.rotmat_to_quat(torch.zeros(2, 4, 4))
    with pytest.raises(InputError, match='must be a torch.Tensor'):
        geo.rotmat_to_quat(np.eye(3)[None])  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# Rigid transforms


def test_se3_compose_inverse_and_transform_points() -> None:
    R1, t1 = random_transform(5, 3)
    R2, t2 = random_transform(5, 4)
    T1, T2 = geo.se3_from_rt(R1, t1), geo.se3_from_rt(R2, t2)
    np.testing.assert_allclose(T1[:, 3].numpy(), np.tile([0, 0, 0, 1.0], (5, 1)))
    points = torch.tensor(np.random.default_rng(5).normal(size=(5, 20, 3)))

    composed = geo.transform_points(geo.se3_compose(T1, T2), points)
    sequential = geo.transform_points(T1, geo.transform_points(T2, points))
    torch.testing.assert_close(composed, sequential)

    expected = np.einsum('bij,bnj->bni', R1.numpy(), points.numpy()) + t1.numpy()[:, None]
    np.testing.assert_allclose(geo.transform_points((R1, t1), points).numpy(), expected)
    np.testing.assert_allclose(geo.transform_points(T1, points).numpy(), expected)
    single = geo.transform_points(T1, points.float())
    assert single.dtype == torch.float32
    np.testing.assert_allclose(single.numpy(), expected, atol=1e-5)

    identity = torch.eye(4, dtype=torch.float64).expand(5, 4, 4)
    torch.testing.assert_close(geo.se3_compose(geo.se3_inverse(T1), T1), identity)
    torch.testing.assert_close(geo.se3_compose(T1, geo.se3_inverse(T1)), identity)


def test_transform_normals_rotates_without_translating() -> None:
    R, _ = random_transform(2, 6)
    normals = torch.nn.functional.normalize(torch.randn(2, 30, 3, dtype=torch.float64), dim=-1)
    rotated = geo.transform_normals(R, normals)
    np.testing.assert_allclose(
        rotated.numpy(), np.einsum('bij,bnj->bni', R.numpy(), normals.numpy())
    )
    torch.testing.assert_close(rotated.norm(dim=-1), torch.ones(2, 30, dtype=torch.float64))


def test_transform_shape_errors() -> None:
    with pytest.raises(InputError, match=r'points must have shape \(B, N, 3\)'):
        geo.transform_points(torch.eye(4)[None], torch.zeros(1, 5, 6))
    with pytest.raises(InputError, match='with B=2'):
        geo.transform_points(torch.eye(4).expand(2, 4, 4), torch.zeros(3, 5, 3))
    with pytest.raises(InputError, match=r't must have shape \(B, 3\)'):
        geo.se3_from_rt(torch.eye(3)[None], torch.zeros(1, 4))
    with pytest.raises(InputError, match='tuple of 3'):
        geo.transform_points((torch.eye(3)[None],) * 3, torch.zeros(1, 5, 3))  # type: ignore


# --------------------------------------------------------------------------------------------
# Kabsch


def test_kabsch_recovers_transform_from_exact_correspondences() -> None:
    R, t = random_transform(8, 7)
    src = torch.tensor(np.random.default_rng(7).normal(size=(8, 50, 3)))
    tgt = geo.transform_points((R, t), src)
    R_est, t_est = geo.weighted_kabsch(src, tgt)
    assert R_est.dtype == torch.float64
    np.testing.assert_allclose(R_est.numpy(), R.numpy(), atol=1e-6)
    np.testing.assert_allclose(t_est.numpy(), t.numpy(), atol=1e-6)


def test_kabsch_ignores_zero_weight_outliers() -> None:
    rng = np.random.default_rng(8)
    R, t = random_transform(4, 8)
    src = torch.tensor(rng.normal(size=(4, 60, 3)))
    tgt = geo.transform_points((R, t), src)
    outliers = torch.tensor(rng.random((4, 60)) < 0.3)
    tgt = torch.where(outliers[..., None], tgt + 5 * torch.randn_like(tgt), tgt)
    weights = (~outliers).double() * torch.tensor(rng.uniform(0.5, 2.0, size=(4, 60)))
    R_est, t_est = geo.weighted_kabsch(src, tgt, weights)
    np.testing.assert_allclose(R_est.numpy(), R.numpy(), atol=1e-6)
    np.testing.assert_allclose(t_est.numpy(), t.numpy(), atol=1e-6)
    R_plain, _ = geo.weighted_kabsch(src, tgt)
    assert np.abs(R_plain.numpy() - R.numpy()).max() > 1e-2


def test_kabsch_reflection_gives_best_proper_rotation() -> None:
    rng = np.random.default_rng(9)
    src = rng.normal(size=(3, 40, 3)) * [3.0, 2.0, 0.5]
    mirrored = src * [1.0, 1.0, -1.0] + rng.normal(scale=0.01, size=src.shape)
    R_est, _ = geo.weighted_kabsch(torch.tensor(src), torch.tensor(mirrored))
    np.testing.assert_allclose(np.linalg.det(R_est.numpy()), 1.0, atol=1e-9)
    for b in range(3):
        a_c = mirrored[b] - mirrored[b].mean(0)
        b_c = src[b] - src[b].mean(0)
        expected, _ = Rotation.align_vectors(a_c, b_c)
        np.testing.assert_allclose(R_est[b].numpy(), expected.as_matrix(), atol=1e-6)


@pytest.mark.parametrize('case', ['generic', 'reflection', 'isotropic'])
def test_kabsch_gradients_match_finite_differences(case: str) -> None:
    gen = torch.Generator().manual_seed(10)
    if case == 'isotropic':
        # Cube corners: all singular values of H are equal, where SVD autograd gives NaN.
        src = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=3)), dtype=torch.float64)
        src = src[None]
        tgt = geo.transform_points(random_transform(1, 10), src)
        weights = torch.ones(1, 8, dtype=torch.float64)
    else:
        src = torch.randn(2, 12, 3, generator=gen, dtype=torch.float64)
        flip = torch.tensor([1.0, 1.0, -1.0 if case == 'reflection' else 1.0], dtype=src.dtype)
        tgt = src * flip + 0.3 * torch.randn(2, 12, 3, generator=gen, dtype=torch.float64)
        weights = torch.rand(2, 12, generator=gen, dtype=torch.float64) + 0.1
    inputs = tuple(x.clone().requires_grad_() for x in (src, tgt, weights))
    assert torch.autograd.gradcheck(geo.weighted_kabsch, inputs)


def test_kabsch_gradient_is_finite_at_scale() -> None:
    gen = torch.Generator().manual_seed(11)
    src = torch.randn(64, 1000, 3, generator=gen, requires_grad=True)
    tgt = (src.detach() + 0.05 * torch.randn(64, 1000, 3, generator=gen)).requires_grad_()
    logits = torch.randn(64, 1000, generator=gen, requires_grad=True)
    R, t = geo.weighted_kabsch(src, tgt, torch.sigmoid(logits))
    (R.square().sum() + t.square().sum() + (R @ src.transpose(-1, -2)).sum()).backward()
    for x in (src, tgt, logits):
        assert x.grad is not None and torch.isfinite(x.grad).all()
    torch.testing.assert_close(torch.linalg.det(R.detach()), torch.ones(64))


def test_kabsch_bfloat16_and_degenerate_weights() -> None:
    R, t = random_transform(2, 12)
    src = torch.randn(2, 100, 3, dtype=torch.float64)
    tgt = geo.transform_points((R, t), src)
    R_bf, t_bf = geo.weighted_kabsch(src.bfloat16(), tgt.bfloat16())
    assert R_bf.dtype == torch.bfloat16 and t_bf.dtype == torch.bfloat16
    np.testing.assert_allclose(R_bf.double().numpy(), R.numpy(), atol=0.05)
    R_zero, t_zero = geo.weighted_kabsch(src, tgt, torch.zeros(2, 100, dtype=torch.float64))
    assert torch.isfinite(R_zero).all() and torch.isfinite(t_zero).all()


def test_kabsch_shape_errors() -> None:
    with pytest.raises(InputError, match='tgt must have shape'):
        geo.weighted_kabsch(torch.zeros(2, 10, 3), torch.zeros(2, 11, 3))
    with pytest.raises(InputError, match=r'weights must have shape \(B, N\)'):
        geo.weighted_kabsch(torch.zeros(2, 10, 3), torch.zeros(2, 10, 3), torch.ones(2, 10, 1))


# --------------------------------------------------------------------------------------------
# Sampling and neighbours


def test_fps_on_a_line_picks_ends_then_middle() -> None:
    line = torch.zeros(2, 11, 3)
    line[..., 0] = torch.arange(11.0)
    line[1, :, 0] = line[1, :, 0].flip(0)
    idx = geo.farthest_point_sample(line, 3)
    assert idx.dtype == torch.long
    assert idx.tolist() == [[0, 10, 5], [0, 10, 5]]


def test_fps_spreads_and_covers() -> None:
    gen = torch.Generator().manual_seed(13)
    clusters = torch.randn(3, 200, 3, generator=gen) * 0.1
    clusters[:, 100:] += 10.0
    idx = geo.farthest_point_sample(clusters, 2)
    assert ((idx[:, 0] < 100) & (idx[:, 1] >= 100)).all()

    points = torch.rand(3, 500, 3, generator=gen, dtype=torch.float64)
    idx = geo.farthest_point_sample(points, 32)
    for b in range(3):
        assert len(set(idx[b].tolist())) == 32
        chosen = points[b, idx[b]]
        pairwise = torch.cdist(chosen, chosen) + torch.eye(32, dtype=torch.float64) * 1e9
        covering_radius = torch.cdist(points[b], chosen).min(dim=1).values.max()
        # Greedy FPS: every pick was at the covering radius of the picks before it.
        assert pairwise.min() >= covering_radius - 1e-12
    torch.testing.assert_close(geo.farthest_point_sample(points, 32), idx, rtol=0, atol=0)


def test_fps_random_start_is_reproducible() -> None:
    points = torch.rand(4, 300, 3, generator=torch.Generator().manual_seed(14))
    first = geo.farthest_point_sample(
        points, 16, 'random', generator=torch.Generator().manual_seed(1)
    )
    second = geo.farthest_point_sample(
        points, 16, 'random', generator=torch.Generator().manual_seed(1)
    )
    assert torch.equal(first, second)
    assert len(set(first[:, 0].tolist())) > 1


def test_fps_argument_errors() -> None:
    with pytest.raises(InputError, match=r'm must be in \[1, N=10\]'):
        geo.farthest_point_sample(torch.zeros(1, 10, 3), 11)
    with pytest.raises(InputError, match='start must be'):
        geo.farthest_point_sample(torch.zeros(1, 10, 3), 2, start='last')


@pytest.mark.parametrize('offset', [0.0, 1000.0])
def test_knn_matches_kdtree(offset: float) -> None:
    rng = np.random.default_rng(15)
    points = rng.random((2, 400, 3)) + offset
    query = rng.random((2, 50, 3)) + offset
    dist, idx = geo.knn(
        torch.tensor(query, dtype=torch.float32), torch.tensor(points, dtype=torch.float32), 8
    )
    assert dist.shape == (2, 50, 8) and idx.dtype == torch.long
    assert (dist[..., 1:] >= dist[..., :-1]).all()
    for b in range(2):
        ref_dist, ref_idx = cKDTree(points[b]).query(query[b], k=8)
        np.testing.assert_array_equal(idx[b].numpy(), ref_idx)
        np.testing.assert_allclose(dist[b].numpy(), ref_dist, atol=1e-3 if offset else 1e-5)


@pytest.mark.parametrize('offset', [0.0, 1000.0])
def test_knn_candidate_searches_agree(offset: float) -> None:
    # The CPU k-d tree and the matmul/top-k search (GPUs, non-finite input) give the same lists.
    rng = np.random.default_rng(16)
    points = torch.tensor(rng.random((3, 300, 3)) + offset, dtype=torch.float32)
    query = torch.tensor(rng.random((3, 40, 3)) + offset, dtype=torch.float32)
    d_tree, i_tree = geo.knn(query, points, 6, search='kdtree')
    d_matmul, i_matmul = geo.knn(query, points, 6, search='matmul')
    assert i_tree.shape == i_matmul.shape == (3, 40, 6)
    # Compare distances: exact ties may be ordered differently.
    torch.testing.assert_close(d_tree, d_matmul, atol=1e-3 if offset else 1e-6, rtol=0)
    assert (i_tree == i_matmul).float().mean() > 0.99
    with pytest.raises(InputError, match='search must be'):
        geo.knn(query, points, 6, search='brute')


def test_knn_distances_are_differentiable_only_where_a_gradient_can_flow() -> None:
    # Without a gradient the k-d tree's own distances come back (no gather, no sort); with one
    # they are recomputed from the neighbours. Both give the same lists and distances.
    rng = np.random.default_rng(17)
    points = torch.tensor(rng.random((2, 200, 3)), dtype=torch.float32, requires_grad=True)
    d_grad, i_grad = geo.knn(points, points, 5)
    with torch.no_grad():
        d_plain, i_plain = geo.knn(points, points, 5)
    d_detached, i_detached = geo.knn(points.detach(), points.detach(), 5)
    assert d_grad.requires_grad and not d_plain.requires_grad
    assert d_plain.dtype == d_detached.dtype == torch.float32
    assert torch.equal(i_grad, i_plain) and torch.equal(i_grad, i_detached)
    torch.testing.assert_close(d_plain, d_grad.detach(), atol=1e-6, rtol=0)
    torch.testing.assert_close(d_detached, d_plain, atol=0, rtol=0)
    d_grad[..., 1].sum().backward()
    assert points.grad is not None and bool(torch.isfinite(points.grad).all())
    assert float(points.grad.abs().sum()) > 0


def test_knn_with_non_finite_points_does_not_raise() -> None:
    points = torch.rand(1, 20, 3)
    points[0, 3] = float('nan')
    _, idx = geo.knn(points, points, 4)
    assert idx.shape == (1, 20, 4) and bool(((idx >= 0) & (idx < 20)).all())
    with pytest.raises(InputError, match='finite points'):
        geo.knn(points, points, 4, search='kdtree')


def test_knn_self_query_and_errors() -> None:
    points = torch.rand(1, 30, 3, dtype=torch.float64)
    dist, idx = geo.knn(points, points, 1)
    assert torch.equal(idx[0, :, 0], torch.arange(30))
    assert (dist == 0).all()
    with pytest.raises(InputError, match=r'k must be in \[1, N=30\]'):
        geo.knn(points, points, 31)
    with pytest.raises(InputError, match=r'points must have shape \(B, N, 3\) with B=2'):
        geo.knn(torch.zeros(2, 5, 3), points, 3)


def test_ball_query_fills_outside_slots_with_nearest() -> None:
    points = torch.zeros(1, 5, 3)
    points[0, :, 0] = torch.tensor([3.0, 1.0, 0.2, 2.0, 10.0])
    query = torch.tensor([[[0.0, 0.0, 0.0], [50.0, 0.0, 0.0]]])
    idx = geo.ball_query(query, points, radius=1.5, k=4)
    # Query 0: sorted neighbours 2 (0.2), 1 (1.0), 3 (2.0), 0 (3.0); radius keeps 2 and 1.
    # Query 1: nothing within the radius, every slot is the nearest point (4).
    assert idx.tolist() == [[[2, 1, 2, 2], [4, 4, 4, 4]]]
    dist, knn_idx = geo.knn(query, points, 4)
    assert torch.equal(geo.ball_query_from_knn(dist, knn_idx, 1.5), idx)
    with pytest.raises(InputError, match='radius must be positive'):
        geo.ball_query_from_knn(dist, knn_idx, 0.0)
    with pytest.raises(InputError, match='idx must have shape'):
        geo.ball_query_from_knn(dist, knn_idx[..., :2], 1.0)


def test_gather_points() -> None:
    points = torch.arange(2 * 5 * 2, dtype=torch.float32).reshape(2, 5, 2)
    idx = torch.tensor([[4, 0], [1, 1]])
    torch.testing.assert_close(
        geo.gather_points(points, idx), torch.stack([points[0, [4, 0]], points[1, [1, 1]]])
    )
    nested = geo.gather_points(points, idx[:, :, None].expand(2, 2, 3))
    assert nested.shape == (2, 2, 3, 2)
    torch.testing.assert_close(nested[1, 0, 2], points[1, 1])
    with pytest.raises(InputError, match='idx must be an integer tensor'):
        geo.gather_points(points, idx.float())
    # The rows are gathered from the flattened batch, so an index past its own cloud must be
    # refused rather than read from the next one.
    for bad in (torch.tensor([[0, 5], [1, 1]]), torch.tensor([[0, 1], [-1, 1]])):
        with pytest.raises(InputError, match=r'idx must lie in \[0, 5\)'):
            geo.gather_points(points, bad)


def test_gather_points_gradient_sums_repeated_indices() -> None:
    points = torch.randn(2, 5, 3, requires_grad=True)
    idx = torch.tensor([[4, 4, 0], [1, 2, 1]])
    weights = torch.randn(2, 3, 3)
    (geo.gather_points(points, idx) * weights).sum().backward()
    expected = torch.zeros(2, 5, 3)
    for b in range(2):
        for m in range(3):
            expected[b, idx[b, m]] += weights[b, m]
    torch.testing.assert_close(points.grad, expected)


# --------------------------------------------------------------------------------------------
# Normals, features, distances


def test_normals_of_noisy_plane_face_the_viewpoint() -> None:
    gen = torch.Generator().manual_seed(16)
    plane = torch.rand(2, 400, 3, generator=gen) * 2 - 1
    plane[..., 2] = 0.002 * torch.randn(2, 400, generator=gen)
    up = geo.estimate_normals(plane, k=16, viewpoint=torch.tensor([[0.0, 0.0, 5.0]] * 2))
    torch.testing.assert_close(up.norm(dim=-1), torch.ones(2, 400))
    assert (up[..., 2] > 0.98).all()
    down = geo.estimate_normals(plane, k=16, viewpoint=torch.tensor([[0.0, 0.0, -5.0]] * 2))
    torch.testing.assert_close(down, -up)


def test_normals_default_orientation_points_outwards() -> None:
    gen = torch.Generator().manual_seed(17)
    sphere = torch.nn.functional.normalize(torch.randn(1, 1000, 3, generator=gen), dim=-1)
    sphere = sphere * 2.0 + torch.tensor([5.0, -3.0, 1.0])
    normals = geo.estimate_normals(sphere, k=12)
    radial = torch.nn.functional.normalize(sphere - torch.tensor([5.0, -3.0, 1.0]), dim=-1)
    assert ((normals * radial).sum(dim=-1) > 0.95).all()
    with pytest.raises(InputError, match=r'k must be in \[3, N=1000\]'):
        geo.estimate_normals(sphere, k=2)
    with pytest.raises(InputError, match=r'viewpoint must have shape \(B, 3\)'):
        geo.estimate_normals(sphere, viewpoint=torch.zeros(3))


def test_point_pair_features_closed_form() -> None:
    p = torch.zeros(1, 1, 3)
    n = torch.tensor([[[0.0, 0.0, 1.0]]])
    nbr_p = torch.tensor([[[[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]]])
    nbr_n = torch.tensor([[[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]]], requires_grad=True)
    ppf = geo.point_pair_features(p, n, nbr_p, nbr_n)
    assert ppf.shape == (1, 1, 2, 4)
    half_pi = math.pi / 2
    torch.testing.assert_close(ppf[0, 0, 0], torch.tensor([half_pi, 0.0, half_pi, 2.0]))
    # The point itself as its own neighbour: d = 0 gives zero angles and a finite gradient.
    torch.testing.assert_close(ppf[0, 0, 1], torch.zeros(4))
    ppf.sum().backward()
    assert nbr_n.grad is not None and torch.isfinite(nbr_n.grad).all()


def test_point_pair_features_invariant_under_rigid_motion() -> None:
    gen = torch.Generator().manual_seed(18)
    points = torch.randn(2, 64, 3, generator=gen, dtype=torch.float64)
    normals = torch.nn.functional.normalize(
        torch.randn(2, 64, 3, generator=gen, dtype=torch.float64), dim=-1
    )
    idx = geo.ball_query(points, points, radius=0.8, k=8)
    R, t = random_transform(2, 18)

    def features(pts: torch.Tensor, nrm: torch.Tensor) -> torch.Tensor:
        return geo.point_pair_features(
            pts, nrm, geo.gather_points(pts, idx), geo.gather_points(nrm, idx)
        )

    before = features(points, normals)
    after = features(geo.transform_points((R, t), points), geo.transform_normals(R, normals))
    torch.testing.assert_close(after, before)
    assert (before[..., :3] >= 0).all() and (before[..., :3] <= math.pi).all()


def test_chamfer_distance() -> None:
    grid = torch.tensor(list(itertools.product(range(4), repeat=3)), dtype=torch.float64)[None]
    torch.testing.assert_close(
        geo.chamfer_distance(grid, grid), torch.zeros(1, dtype=torch.float64)
    )
    shifted = grid + torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64)
    # Each point's nearest neighbour is its own shifted copy: 0.1^2 each way.
    torch.testing.assert_close(
        geo.chamfer_distance(grid, shifted), torch.tensor([0.02], dtype=torch.float64)
    )

    rng = np.random.default_rng(19)
    a, b = rng.random((50, 3)), rng.random((70, 3))
    expected = (cKDTree(b).query(a)[0] ** 2).mean() + (cKDTree(a).query(b)[0] ** 2).mean()
    ours = geo.chamfer_distance(torch.tensor(a)[None], torch.tensor(b)[None])
    np.testing.assert_allclose(ours.numpy(), [expected])
    with pytest.raises(InputError, match=r'b must have shape \(B, M, 3\)'):
        geo.chamfer_distance(torch.zeros(1, 5, 3), torch.zeros(1, 5, 6))


@pytest.mark.parametrize('device', DEVICES)
def test_functions_run_on_device(device: str) -> None:
    gen = torch.Generator().manual_seed(20)
    points = torch.rand(2, 256, 3, generator=gen).to(device)
    R, t = (x.float().to(device) for x in random_transform(2, 20))
    R_est, t_est = geo.weighted_kabsch(points, geo.transform_points((R, t), points))
    torch.testing.assert_close(R_est, R, atol=1e-4, rtol=0)
    torch.testing.assert_close(t_est, t, atol=1e-4, rtol=0)
    assert R_est.device == points.device
    assert geo.farthest_point_sample(points, 16, 'random').device == points.device
    assert geo.estimate_normals(points).device == points.device
    assert geo.chamfer_distance(points, points).abs().max() < 1e-6


def test_kabsch_under_bf16_autocast_stays_full_precision_and_differentiable() -> None:
    gen = torch.Generator().manual_seed(21)
    src = torch.randn(2, 50, 3, generator=gen, requires_grad=True)
    R_gt = geo.euler_to_rotmat(torch.tensor([[10.0, 20.0, 30.0], [5.0, -15.0, 40.0]]))
    tgt = src.detach() @ R_gt.transpose(1, 2) + 0.1
    with torch.autocast('cpu', dtype=torch.bfloat16):
        R, t = geo.weighted_kabsch(src, tgt)
    assert R.dtype == torch.float32
    torch.testing.assert_close(R, R_gt, atol=1e-4, rtol=0)
    (R.sum() + t.sum()).backward()
    assert src.grad is not None and torch.isfinite(src.grad).all()
