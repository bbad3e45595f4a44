"""The rotation-invariant ROPNet (``model.frame: invariant``): equivariant in any world frame,
trainable, and warm-started from a coordinate network's weights."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_model import SMALL, fit_one_batch, make_batch

from ropnet_core import geometry
from ropnet_core.config import LossConfig
from ropnet_core.frames import random_frame
from ropnet_core.losses import ROPNetLoss
from ropnet_core.model import ROPNet
from ropnet_core.training.weights import copy_matching_weights

INVARIANT = dataclasses.replace(SMALL, frame='invariant')


def in_frame(cloud: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """A (B, N, 6) cloud moved by the world frame G (4, 4): points and normals."""
    return torch.cat(
        [cloud[..., :3] @ G[:3, :3].T + G[:3, 3], cloud[..., 3:] @ G[:3, :3].T], dim=-1
    )


@pytest.mark.parametrize('seed', [1, 2, 3])
def test_the_estimate_moves_with_the_world_frame(seed: int) -> None:
    torch.manual_seed(0)
    model = ROPNet(INVARIANT).eval()
    batch = make_batch(2, 96, seed=seed)
    G = torch.from_numpy(random_frame(np.random.default_rng(seed), offset_max=2.0)).float()
    with torch.no_grad():
        plain = model(batch['src'], batch['tgt'])
        framed = model(in_frame(batch['src'], G), in_frame(batch['tgt'], G))
    expected = G @ plain.T_target_source @ torch.linalg.inv(G)
    torch.testing.assert_close(framed.T_target_source, expected, atol=2e-5, rtol=0)
    torch.testing.assert_close(framed.overlap_src, plain.overlap_src, atol=1e-5, rtol=0)
    # T0 is the centroid offset, with no rotation.
    T0 = framed.transforms[0]
    torch.testing.assert_close(T0[:, :3, :3], torch.eye(3).expand(2, 3, 3))


def test_the_invariant_network_has_no_transformation_decoder() -> None:
    model = ROPNet(INVARIANT)
    assert not any(name.startswith('cg.transform_decoder') for name, _ in model.named_parameters())
    assert model.transformer.embedding.first.in_features == 4


def test_training_lowers_the_loss_on_one_batch() -> None:
    torch.manual_seed(4)
    loss_fn = ROPNetLoss(LossConfig(weight_init=0.0, weight_similarity=1.0))
    losses = fit_one_batch(ROPNet(INVARIANT), loss_fn)
    assert np.isfinite(losses).all()
    assert min(losses[-5:]) < 0.5 * losses[0], losses


def test_training_and_inference_layouts_give_the_same_features() -> None:
    torch.manual_seed(2)
    model = ROPNet(INVARIANT).eval()
    batch = make_batch(1, 80, seed=9)
    xyz, normals = batch['src'][..., :3], batch['src'][..., 3:]
    nbrs = model.neighbours(xyz)
    ppf = model.transformer.embedding.point_pair_features(xyz, normals, nbrs)
    with torch.no_grad():
        inference = model.transformer.embedding(xyz, nbrs, ppf)
    training = model.transformer.embedding(xyz, nbrs, ppf).detach()
    torch.testing.assert_close(inference, training, atol=1e-5, rtol=1e-5)


def test_warm_start_takes_the_ppf_columns_of_a_coordinate_network() -> None:
    torch.manual_seed(0)
    coordinate = ROPNet(SMALL)
    invariant = ROPNet(INVARIANT)
    copied, kept = copy_matching_weights(invariant, coordinate)
    name = 'transformer.embedding.first.weight'
    assert name in copied
    torch.testing.assert_close(
        invariant.state_dict()[name], coordinate.state_dict()[name][:, 6:], atol=0, rtol=0
    )
    # The encoder's first layer reads other channels and keeps its initialisation.
    assert 'cg.encoder.0.weight' in kept


def test_a_shared_target_gives_what_its_copies_give() -> None:
    torch.manual_seed(3)
    model = ROPNet(INVARIANT).eval()
    batch = make_batch(3, 72, seed=4)
    tgt = batch['tgt'][:1]
    with torch.no_grad():
        shared = model(batch['src'], tgt)
        copies = model(batch['src'], tgt.expand(3, -1, -1))
    torch.testing.assert_close(shared.T_target_source, copies.T_target_source, atol=1e-5, rtol=0)
    assert geometry.se3_inverse(shared.T_target_source).isfinite().all()
