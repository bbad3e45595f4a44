"""ROPNet model, losses and checkpoints: shapes, exactness of the speed-ups, learning, errors."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from ropnet_core import geometry
from ropnet_core.checkpoint import load_checkpoint, load_model, save_checkpoint
from ropnet_core.config import CGConfig, LossConfig, ModelConfig, TFMRConfig
from ropnet_core.errors import CheckpointError, InputError
from ropnet_core.losses import ROPNetLoss
from ropnet_core.model import PPFEmbedding, ROPNet, ROPNetOutput, bf16_inference_copy

SMALL = ModelConfig(
    cg=CGConfig(
        encoder_channels=(16, 16, 32),
        transform_decoder_channels=(32, 7),
        overlap_decoder_channels=(32, 2),
    ),
    tfmr=TFMRConfig(
        num_neighbors=8,
        local_channels=(16, 32),
        attention_channels=32,
        num_attention_blocks=2,
        group_norm_groups=4,
        top_n1=48,
    ),
)


def ellipsoid_cloud(n: int, generator: torch.Generator) -> torch.Tensor:
    """(n, 6) points on an ellipsoid with outward unit normals."""
    axes = torch.tensor([0.8, 0.5, 0.3])
    d = F.normalize(torch.randn(n, 3, generator=generator), dim=-1)
    xyz = d * axes
    normals = F.normalize(xyz / axes**2, dim=-1)
    return torch.cat([xyz, normals], dim=-1)


def make_batch(
    batch: int, n: int, seed: int = 0, max_angle_deg: float = 30.0
) -> dict[str, torch.Tensor]:
    """Partial pairs: the target is the source's 3/4 with the largest x, moved by a known T."""
    gen = torch.Generator().manual_seed(seed)
    src = torch.stack([ellipsoid_cloud(n, gen) for _ in range(batch)])
    m = 3 * n // 4
    order = src[..., 0].argsort(dim=1)[:, n - m :]
    tgt_base = geometry.gather_points(src, order)
    angles = (torch.rand(batch, 3, generator=gen) * 2 - 1) * max_angle_deg
    rot = geometry.euler_to_rotmat(angles)
    trans = (torch.rand(batch, 3, generator=gen) - 0.5) * 0.5
    T_gt = geometry.se3_from_rt(rot, trans)
    tgt = torch.cat(
        [
            geometry.transform_points(T_gt, tgt_base[..., :3]),
            geometry.transform_normals(rot, tgt_base[..., 3:]),
        ],
        dim=-1,
    )
    overlap_src = torch.zeros(batch, n, dtype=torch.bool).scatter_(1, order, True)
    return {
        'src': src,
        'tgt': tgt,
        'T_gt': T_gt,
        'overlap_src': overlap_src,
        'overlap_tgt': torch.ones(batch, m, dtype=torch.bool),
    }


def assert_proper_rotation(T: torch.Tensor) -> None:
    rot = T[:, :3, :3].double()
    eye = torch.eye(3, dtype=rot.dtype).expand_as(rot)
    torch.testing.assert_close(rot.transpose(1, 2) @ rot, eye, atol=1e-4, rtol=0)
    torch.testing.assert_close(
        torch.linalg.det(rot), torch.ones(rot.shape[0], dtype=rot.dtype), atol=1e-4, rtol=0
    )
    torch.testing.assert_close(T[:, 3], torch.tensor([0.0, 0, 0, 1]).expand(T.shape[0], 4))


def test_paper_sizes_give_proper_rotations_and_typed_output() -> None:
    torch.manual_seed(0)
    model = ROPNet().eval()
    batch = make_batch(2, 717)
    with torch.inference_mode():
        out = model(batch['src'], batch['tgt'])
    assert isinstance(out, ROPNetOutput)
    assert out.T_target_source.shape == (2, 4, 4)
    assert len(out.transforms) == 1 + ModelConfig().tfmr.iters_test
    for T in out.transforms:
        assert_proper_rotation(T)
    assert out.overlap_src.shape == (2, 717) and out.overlap_tgt.shape == (2, 537)
    assert ((out.overlap_src >= 0) & (out.overlap_src <= 1)).all()
    # top-prob 0.4 of top-N1 448 at test time.
    assert out.representative_idx.shape == (2, round(0.4 * 448))
    assert out.similarity is None
    # Without the target's overlap decoder the pose and the source scores are the same.
    with torch.inference_mode():
        lean = model(batch['src'], batch['tgt'], target_overlap=False)
    assert lean.overlap_tgt is None and lean.overlap_logits_tgt is None
    torch.testing.assert_close(lean.T_target_source, out.T_target_source)
    torch.testing.assert_close(lean.overlap_src, out.overlap_src)


def test_cg_global_features_vary_between_clouds_at_initialisation() -> None:
    # A shrinking initialisation makes max-pooled features (nearly) constant across clouds, and
    # the CG module then never learns (its initial pose and overlap stay at the prior).
    torch.manual_seed(14)
    model = ROPNet()
    batch = make_batch(8, 256, seed=15)
    stretch = 0.3 + 0.7 * torch.rand(8, 1, 3, generator=torch.Generator().manual_seed(16))
    with torch.no_grad():
        features = model.cg.encoder(batch['src'][..., :3] * stretch)
    global_features = features.max(dim=1).values
    alive = (features > 0).flatten(0, 1).any(dim=0).float().mean()
    assert float(alive) > 0.8
    assert float(global_features.std(dim=0).mean()) > 0.05 * float(global_features.mean())


def test_training_mode_uses_train_time_constants() -> None:
    torch.manual_seed(0)
    model = ROPNet(SMALL).train()
    batch = make_batch(2, 64)
    out = model(batch['src'], batch['tgt'])
    assert len(out.transforms) == 2
    assert out.representative_idx.shape == (2, round(0.6 * 48))
    assert out.similarity is not None and out.similarity.shape == (2, 48, 48)
    assert set(out.representative_idx[0].tolist()) <= set(out.similarity_idx[0].tolist())


def test_cg_module_alone_trains_only_the_cg_parameters() -> None:
    torch.manual_seed(3)
    model = ROPNet(SMALL).train()
    batch = make_batch(2, 64)
    out = model(batch['src'], batch['tgt'], num_iters=0)
    assert len(out.transforms) == 1 and out.similarity is None
    assert out.representative_idx.shape == (2, 48)  # the CG module's top-N1 points
    terms = ROPNetLoss(LossConfig(weight_similarity=1.0))(out, batch)
    values = terms.as_floats()
    assert values['fin'] == 0.0 and values['sim'] == 0.0 and values['init'] > 0
    terms.total.backward()
    assert all(p.grad is None for p in model.transformer.parameters())
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.cg.parameters())
    with pytest.raises(InputError, match='num_iters must be at least 0'):
        model(batch['src'], batch['tgt'], num_iters=-1)


def test_factorised_overlap_decoder_equals_plain_form() -> None:
    torch.manual_seed(1)
    plain_cfg = dataclasses.replace(
        SMALL, cg=dataclasses.replace(SMALL.cg, factorized_overlap_decoder=False)
    )
    fast, plain = ROPNet(SMALL), ROPNet(plain_cfg)
    plain.load_state_dict(fast.state_dict())
    batch = make_batch(2, 64)
    _, _, logits_fast, _ = fast.cg(batch['src'][..., :3], batch['tgt'][..., :3])
    _, _, logits_plain, _ = plain.cg(batch['src'][..., :3], batch['tgt'][..., :3])
    torch.testing.assert_close(logits_fast, logits_plain, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize('training_layout', [True, False])
def test_ppf_embedding_factorisation_equals_concatenated_input(training_layout: bool) -> None:
    # Gradients select the channels-first layout; inference the channels-last one.
    torch.manual_seed(2)
    model = ROPNet(SMALL)
    emb = model.transformer.embedding
    cloud = make_batch(1, 64)['src']
    xyz, normals = cloud[..., :3], cloud[..., 3:]
    idx = model.neighbours(xyz)
    nbr_xyz = geometry.gather_points(xyz, idx)
    ppf = geometry.point_pair_features(xyz, normals, nbr_xyz, geometry.gather_points(normals, idx))
    # The plain form of the paper: one shared MLP over [m_i, m_i - x, PPF_i], then max over k.
    h = emb.first(torch.cat([nbr_xyz, nbr_xyz - xyz[:, :, None], ppf], dim=-1))
    for layer in [emb.first_norm, torch.nn.ReLU(), *emb.rest]:
        if isinstance(layer, torch.nn.GroupNorm):  # the plain, channels-last evaluation
            h = F.group_norm(
                h.permute(0, 3, 1, 2), layer.num_groups, layer.weight, layer.bias, layer.eps
            ).permute(0, 2, 3, 1)
        elif isinstance(layer, torch.nn.Linear):
            h = F.linear(h, layer.weight, layer.bias)
        else:
            h = layer(h)
    expected = h.max(dim=2).values
    with torch.set_grad_enabled(training_layout):
        fast = emb(xyz, idx, emb.point_pair_features(xyz, normals, idx)).transpose(1, 2)
    assert fast.requires_grad == training_layout
    torch.testing.assert_close(fast, expected, atol=1e-5, rtol=1e-5)


def test_ppf_features_are_reused_exactly_after_a_rigid_motion() -> None:
    model = ROPNet(SMALL)
    batch = make_batch(2, 64)
    xyz, normals = batch['src'][..., :3], batch['src'][..., 3:]
    rot = batch['T_gt'][:, :3, :3]
    idx = model.neighbours(xyz)
    moved = PPFEmbedding.point_pair_features(
        geometry.transform_points(batch['T_gt'], xyz),
        geometry.transform_normals(rot, normals),
        idx,
    )
    torch.testing.assert_close(
        moved, PPFEmbedding.point_pair_features(xyz, normals, idx), atol=1e-4, rtol=1e-4
    )


def test_offset_attention_equals_plain_column_normalised_form() -> None:
    torch.manual_seed(12)
    block = ROPNet(SMALL).transformer.blocks[0]
    x = torch.randn(2, 32, 50)
    q = torch.einsum('oc,bcn->bon', block.q.weight, x)
    k = torch.einsum('oc,bcn->bon', block.k.weight, x)
    v = torch.einsum('oc,bcn->bon', block.v.weight, x) + block.v.bias[:, None]
    energy = q.transpose(1, 2) @ k
    s = torch.softmax(energy, dim=-1)
    s = s / (1e-9 + s.sum(dim=1, keepdim=True))  # norm(): every column sums to one
    offset = x - v @ s
    trans = torch.einsum('oc,bcn->bon', block.trans.weight, offset) + block.trans.bias[:, None]
    expected = x + F.relu(block.norm(trans))
    torch.testing.assert_close(block(x), expected, atol=1e-5, rtol=1e-5)


def test_precomputed_neighbours_give_the_same_output() -> None:
    torch.manual_seed(13)
    model = ROPNet(SMALL).eval()
    batch = make_batch(2, 64)
    nbrs = (model.neighbours(batch['src'][..., :3]), model.neighbours(batch['tgt'][..., :3]))
    with torch.inference_mode():
        plain = model(batch['src'], batch['tgt'])
        given = model(batch['src'], batch['tgt'], neighbours=nbrs)
    assert torch.equal(plain.T_target_source, given.T_target_source)
    with pytest.raises(InputError, match='precomputed neighbours'):
        model(batch['src'], batch['tgt'], neighbours=(nbrs[0][:, :10], nbrs[1]))


def test_inference_similarity_scaled_by_norms_equals_unit_features() -> None:
    """Without gradients the similarity is the product of the raw features scaled by their
    inverse norms; with them, the product of unit features. Same matrix, same registration."""
    torch.manual_seed(19)
    model = ROPNet(SMALL).eval()
    batch = make_batch(2, 64)
    with torch.no_grad():
        scaled = model(batch['src'], batch['tgt'])
    with torch.enable_grad():
        unit = model(batch['src'], batch['tgt'])
    torch.testing.assert_close(
        scaled.T_target_source, unit.T_target_source.detach(), atol=1e-5, rtol=0
    )
    assert torch.equal(scaled.representative_idx, unit.representative_idx)
    xyz, normals = batch['src'][..., :3], batch['src'][..., 3:]
    with torch.no_grad():
        nbrs = model.neighbours(xyz)
        ppf = PPFEmbedding.point_pair_features(xyz, normals, nbrs)
        raw = model.transformer(xyz, nbrs, ppf, unit=False)
        units = model.transformer(xyz, nbrs, ppf)
    torch.testing.assert_close(units, F.normalize(raw, dim=-1))
    torch.testing.assert_close(units.norm(dim=-1), torch.ones(2, 64))


def test_a_shared_target_gives_what_its_copies_give() -> None:
    torch.manual_seed(17)
    model = ROPNet(SMALL).eval()
    batch = make_batch(3, 64)
    one_target = batch['tgt'][:1]
    with torch.inference_mode():
        shared = model(batch['src'], one_target)
        copied = model(batch['src'], one_target.expand(3, -1, -1).contiguous())
    for a, b in (
        (shared.T_target_source, copied.T_target_source),
        (shared.overlap_src, copied.overlap_src),
        (shared.overlap_tgt, copied.overlap_tgt),
    ):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    assert shared.overlap_tgt.shape == (3, one_target.shape[1])
    assert torch.equal(shared.representative_idx, copied.representative_idx)
    with pytest.raises(InputError, match='batch sizes differ'):
        model(batch['src'], batch['tgt'][:2])


def test_neighbour_lists_survive_rigid_motion() -> None:
    model = ROPNet(SMALL)
    batch = make_batch(2, 64)
    moved = geometry.transform_points(batch['T_gt'], batch['src'][..., :3])
    assert torch.equal(model.neighbours(batch['src'][..., :3]), model.neighbours(moved))


def test_dilated_neighbours_take_every_dth_nearest_within_the_radius() -> None:
    # Points on a line at 0, 1, 2, ...: point 0's sorted neighbours are 0, 1, 2, ... at those
    # distances.
    xyz = torch.zeros(1, 20, 3)
    xyz[0, :, 0] = torch.arange(20.0)
    config = dataclasses.replace(
        SMALL,
        tfmr=dataclasses.replace(SMALL.tfmr, num_neighbors=4, radius=6.5, neighbour_dilation=3),
    )
    nbrs = ROPNet(config).neighbours(xyz)
    # Ranks 0, 3, 6, 9 of the 12 nearest; 9 lies beyond the radius, so it is the nearest (0).
    assert nbrs[0, 0].tolist() == [0, 3, 6, 0]
    plain = ROPNet(
        dataclasses.replace(config, tfmr=dataclasses.replace(config.tfmr, neighbour_dilation=1))
    ).neighbours(xyz)
    assert torch.equal(plain, geometry.ball_query(xyz, xyz, radius=6.5, k=4))
    assert plain[0, 0].tolist() == [0, 1, 2, 3]


def test_dilated_neighbours_spread_over_a_cloud_smaller_than_the_span() -> None:
    xyz = torch.zeros(1, 6, 3)
    xyz[0, :, 0] = torch.arange(6.0)
    config = dataclasses.replace(
        SMALL,
        tfmr=dataclasses.replace(SMALL.tfmr, num_neighbors=3, radius=100.0, neighbour_dilation=4),
    )
    # Span min(3 * 4, 6) = 6: ranks 0, 2, 4.
    assert ROPNet(config).neighbours(xyz)[0, 0].tolist() == [0, 2, 4]
    with pytest.raises(InputError, match='neighbour_dilation must be at least 1'):
        ROPNet(
            dataclasses.replace(
                config, tfmr=dataclasses.replace(config.tfmr, neighbour_dilation=0)
            )
        )


def fit_one_batch(model: ROPNet, loss_fn: ROPNetLoss, steps: int = 60) -> list[float]:
    """The total loss of each of ``steps`` Adam steps (lr 3e-3) on one fixed batch."""
    model.train()
    batch = make_batch(2, 64, seed=5)
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(steps):
        terms = loss_fn(model(batch['src'], batch['tgt']), batch)
        optimiser.zero_grad()
        terms.total.backward()
        optimiser.step()
        losses.append(float(terms.total.detach()))
    return losses


def test_overfitting_one_batch_lowers_the_loss() -> None:
    torch.manual_seed(4)
    losses = fit_one_batch(ROPNet(SMALL), ROPNetLoss(LossConfig()))
    assert all(torch.isfinite(torch.tensor(losses)))
    assert min(losses[-5:]) < 0.4 * losses[0], losses


def test_seeded_runs_are_deterministic() -> None:
    def run() -> torch.Tensor:
        torch.manual_seed(7)
        model = ROPNet(SMALL).train()
        batch = make_batch(2, 64, seed=8)
        optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
        for _ in range(3):
            terms = ROPNetLoss()(model(batch['src'], batch['tgt']), batch)
            optimiser.zero_grad()
            terms.total.backward()
            optimiser.step()
        return model.eval()(batch['src'], batch['tgt']).T_target_source.detach()

    assert torch.equal(run(), run())


def test_similarity_loss_is_finite_and_trains_features() -> None:
    torch.manual_seed(9)
    model = ROPNet(SMALL).train()
    batch = make_batch(2, 64)
    terms = ROPNetLoss(LossConfig(weight_similarity=1.0))(model(batch['src'], batch['tgt']), batch)
    assert float(terms.sim) > 0
    terms.total.backward()
    grad = model.transformer.blocks[0].q.weight.grad
    assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_bf16_autocast_forward_is_close_to_fp32() -> None:
    torch.manual_seed(10)
    model = ROPNet(SMALL).eval()
    batch = make_batch(2, 64)
    with torch.inference_mode():
        ref = model(batch['src'], batch['tgt']).transforms[0]
        with torch.autocast('cpu', dtype=torch.bfloat16):
            out = model(batch['src'], batch['tgt'])
    assert out.T_target_source.dtype == torch.float32
    assert_proper_rotation(out.T_target_source)
    torch.testing.assert_close(out.transforms[0], ref, atol=0.05, rtol=0.05)


def test_bf16_inference_copy_gives_bit_identical_outputs_and_leaves_the_model_alone() -> None:
    torch.manual_seed(11)
    model = ROPNet(SMALL).eval()
    copied = bf16_inference_copy(model)
    batch = make_batch(2, 64)
    with torch.inference_mode(), torch.autocast('cpu', dtype=torch.bfloat16):
        ref = model(batch['src'], batch['tgt'])
        out = copied(batch['src'], batch['tgt'])
    for a, b in ((ref.T_target_source, out.T_target_source), (ref.overlap_src, out.overlap_src)):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert copied.cg.encoder[0].weight.dtype == torch.bfloat16
    assert copied.transformer.blocks[0].q.weight.dtype == torch.bfloat16
    # The embedding's first layer is summed blockwise before use and stays fp32.
    assert copied.transformer.embedding.first.weight.dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in model.parameters())


@pytest.mark.parametrize(
    'src, match',
    [
        (torch.zeros(64, 6), r'shape \(B, N, 6\)'),
        (torch.zeros(1, 64, 3), r'shape \(B, N, 6\)'),
        (torch.zeros(1, 4, 6), 'at least 8'),
        (torch.full((1, 64, 6), float('nan')), 'NaN'),
    ],
)
def test_bad_input_raises_clear_errors(src: torch.Tensor, match: str) -> None:
    model = ROPNet(SMALL).eval()
    with pytest.raises(InputError, match=match):
        model(src, make_batch(1, 64)['tgt'])


def test_checkpoint_round_trip_fp16_and_errors(tmp_path) -> None:
    torch.manual_seed(11)
    model = ROPNet(SMALL).eval()
    path = save_checkpoint(tmp_path / 'm.pt', model, extra={'epoch': 3}, half=True)
    state, config, extra = load_checkpoint(path)
    assert set(state) == set(model.state_dict())
    assert config == SMALL and extra == {'epoch': 3}
    loaded = load_model(path)
    for name, tensor in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], tensor, atol=2e-3, rtol=2e-3)

    with pytest.raises(CheckpointError, match='does not exist'):
        load_model(tmp_path / 'missing.pt')
    truncated = tmp_path / 'truncated.pt'
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match='truncated.pt cannot be read'):
        load_model(truncated)
    foreign = tmp_path / 'foreign.pt'
    torch.save({'weights': torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match='not a ROPNet checkpoint'):
        load_model(foreign)
    with pytest.raises(CheckpointError, match='different model config'):
        load_model(path, config=ModelConfig())
    other = tmp_path / 'other.pt'
    save_checkpoint(other, model)
    payload = torch.load(other, weights_only=True)
    payload['state_dict']['cg.encoder.0.weight'] = torch.zeros(5, 5)
    torch.save(payload, other)
    with pytest.raises(CheckpointError, match=r'other.pt does not match .*cg.encoder.0.weight'):
        load_model(other)


def test_checkpoint_loading_refuses_pickled_code(tmp_path) -> None:
    class Evil:
        def __reduce__(self):
            return (print, ('executed',))

    path = tmp_path / 'evil.pt'
    torch.save({'format': 'ropnet-checkpoint', 'payload': Evil()}, path)
    with pytest.raises(CheckpointError, match='cannot be read'):
        load_model(path)
