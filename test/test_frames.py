"""Random world frames and the canonical frame: exact conjugation, equivariance, invariance."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ropnet_core.config import ModelConfig, PairConfig, TFMRConfig
from ropnet_core.data.pairs import make_pair
from ropnet_core.errors import InputError
from ropnet_core.frames import canonical_frame, conjugate, pair_in_frame, random_frame
from ropnet_core.metrics import registration_errors
from ropnet_core.model import ROPNet


def _shape(rng: np.random.Generator, count: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """An anisotropic, asymmetric blob with unit normals."""
    points = rng.normal(size=(count, 3)) * np.array([1.0, 0.6, 0.3])
    points[:, 0] += 0.4 * points[:, 1] ** 2
    points /= np.linalg.norm(points, axis=1).max()
    normals = rng.normal(size=(count, 3))
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_random_frame_is_rigid_and_haar_uniform() -> None:
    rng = np.random.default_rng(0)
    frames = np.stack([random_frame(rng, offset_max=2.0) for _ in range(4000)])
    rotations = frames[:, :3, :3]
    assert np.allclose(rotations @ rotations.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(rotations), 1.0)
    assert np.abs(frames[:, :3, 3]).max() <= 2.0
    # Haar measure: the rotation angle has density (1 - cos a) / pi, mean pi / 2 + 2 / pi.
    angles = np.arccos(np.clip((np.trace(rotations, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert angles.mean() == pytest.approx(np.pi / 2 + 2 / np.pi, abs=0.03)
    with pytest.raises(InputError, match='offset_max'):
        random_frame(rng, offset_max=-1.0)


def test_pair_in_frame_conjugates_the_ground_truth_exactly() -> None:
    rng = np.random.default_rng(1)
    points, normals = _shape(rng)
    pair = make_pair(points, normals, PairConfig(noise=False), rng, train=False)
    G = random_frame(rng)
    src, tgt, T = pair_in_frame(pair.src, pair.tgt, pair.T_gt, G)
    # T' maps the moved source onto the moved target as T mapped the originals, in float64.
    T_gt = pair.T_gt.astype(np.float64)
    expected = (pair.src[:, :3] @ T_gt[:3, :3].T + T_gt[:3, 3]) @ G[:3, :3].T + G[:3, 3]
    assert np.abs(src[:, :3] @ T[:3, :3].T + T[:3, 3] - expected).max() < 1e-12
    assert np.abs(src[:, 3:] - pair.src[:, 3:] @ G[:3, :3].T).max() < 1e-12
    assert np.abs(T - G @ T_gt @ np.linalg.inv(G)).max() < 1e-12
    assert np.abs(conjugate(T, np.linalg.inv(G)) - T_gt).max() < 1e-12
    assert tgt.dtype == np.float64


def test_random_frame_pairs_are_the_paper_pairs_in_a_frame() -> None:
    rng_shape = np.random.default_rng(2)
    points, normals = _shape(rng_shape)
    paper = make_pair(points, normals, PairConfig(), np.random.default_rng(7), train=False)
    framed = make_pair(
        points, normals, PairConfig(random_frame=True), np.random.default_rng(7), train=False
    )
    np.testing.assert_array_equal(paper.overlap_src, framed.overlap_src)
    # Undo the frame: G maps the paper target onto the framed one.
    G_rot, _, _, _ = np.linalg.lstsq(
        paper.tgt[:, :3] - paper.tgt[:, :3].mean(0),
        framed.tgt[:, :3] - framed.tgt[:, :3].mean(0),
        rcond=None,
    )
    assert np.allclose(G_rot.T @ G_rot, np.eye(3), atol=1e-4)
    # An identity predictor: the same Error(R) in both protocols (the rotation is conjugated).
    identity = torch.eye(4, dtype=torch.float64)[None]
    errors = [
        registration_errors(identity, torch.from_numpy(p.T_gt).double()[None]).error_r_deg
        for p in (paper, framed)
    ]
    assert float(errors[0]) == pytest.approx(float(errors[1]), abs=1e-3)


def test_canonical_frame_is_equivariant() -> None:
    rng = np.random.default_rng(3)
    points, _ = _shape(rng, 700)
    # A cloud whose two largest variances are equal: the skew direction fixes the axes.
    flat = rng.normal(size=(700, 3)) * np.array([1.0, 1.0, 0.2])
    flat[:, 0] += 0.5 * np.abs(flat[:, 1])
    for cloud in (points, flat):
        C = canonical_frame(torch.from_numpy(cloud)[None])[0].numpy()
        assert np.allclose(C[:3, :3] @ C[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(C[:3, :3]) == pytest.approx(1.0)
        for _ in range(5):
            G = random_frame(rng)
            moved = cloud @ G[:3, :3].T + G[:3, 3]
            C_moved = canonical_frame(torch.from_numpy(moved)[None])[0].numpy()
            assert np.abs(C_moved - C @ np.linalg.inv(G)).max() < 1e-9
    with pytest.raises(InputError, match='points'):
        canonical_frame(torch.zeros(1, 2, 3))


def test_canonical_model_gives_the_same_motion_in_every_frame() -> None:
    torch.manual_seed(0)
    config = ModelConfig(
        tfmr=TFMRConfig(num_neighbors=8, local_channels=(16, 32), attention_channels=32),
        frame='canonical',
    )
    model = ROPNet(config).eval()
    rng = np.random.default_rng(4)
    points, normals = _shape(rng)
    pair = make_pair(points, normals, PairConfig(num_points=256), rng, train=False)
    src, tgt = torch.from_numpy(pair.src)[None], torch.from_numpy(pair.tgt)[None]
    with torch.no_grad():
        T = model(src, tgt).T_target_source[0].double().numpy()
        for _ in range(3):
            G = random_frame(rng)
            src_g, tgt_g, _ = pair_in_frame(pair.src, pair.tgt, pair.T_gt, G)
            T_g = model(
                torch.from_numpy(src_g).float()[None], torch.from_numpy(tgt_g).float()[None]
            ).T_target_source[0]
            # The same relative motion, expressed in the new frame.
            np.testing.assert_allclose(T_g.double().numpy(), conjugate(T, G), atol=2e-4)
    # The paper's frame is not invariant: the same weights in the input frame disagree.
    plain = ROPNet(dataclasses.replace(config, frame='input')).eval()
    plain.load_state_dict(model.state_dict())
    with torch.no_grad():
        T_plain = plain(src, tgt).T_target_source[0].double().numpy()
        src_g, tgt_g, _ = pair_in_frame(pair.src, pair.tgt, pair.T_gt, G)
        T_plain_g = plain(
            torch.from_numpy(src_g).float()[None], torch.from_numpy(tgt_g).float()[None]
        ).T_target_source[0]
    assert np.abs(T_plain_g.double().numpy() - conjugate(T_plain, G)).max() > 1e-2


def test_model_frame_is_validated() -> None:
    with pytest.raises(InputError, match='model.frame'):
        ModelConfig(frame='upright')
