"""ropnet-train's schedules: learning-rate warm-up and final decay, the moving average of the
weights, the rotation and point-count curricula, CG-first steps and bf16 training.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch
import yaml
from tiny_training import TINY, TINY_MODEL, options, read_csv
from torch.utils.data import default_collate

from ropnet_core import geometry
from ropnet_core.checkpoint import load_checkpoint, load_model
from ropnet_core.data.modelnet import load_split
from ropnet_core.data.pairs import PairDataset, crop_count
from ropnet_core.errors import InputError
from ropnet_core.model import ROPNet
from ropnet_core.training import (
    WeightAverage,
    final_decay_factor,
    merge_config,
    scale_pair_rotations,
    train,
    weights_digest,
)


def test_warmup_scales_the_first_steps(tmp_path: Path, dataset: Path) -> None:
    config = merge_config(TINY, {'train': {'warmup_steps': 4}})
    train(config, options(tmp_path / 'run', dataset, max_steps=2, val_pairs=0))
    rows = read_csv(tmp_path / 'run' / 'train_log.csv')
    assert [float(r['lr']) for r in rows] == pytest.approx([0.25e-4, 0.5e-4])
    assert not (tmp_path / 'run' / 'best.pt').exists()


def test_final_decay_brings_the_learning_rate_down_to_zero_over_the_last_steps(
    tmp_path: Path, dataset: Path
) -> None:
    config = merge_config(TINY, {'train': {'final_decay_fraction': 0.5}})
    train(config, options(tmp_path / 'run', dataset, max_steps=4, val_pairs=0))
    rows = read_csv(tmp_path / 'run' / 'train_log.csv')
    # Progress before each step is 0, 1/4, 2/4, 3/4 of max_steps: flat, then linear to zero
    # (the cosine's epoch steps move the base rate by under 0.2 % here).
    assert [float(r['lr']) for r in rows] == pytest.approx([1e-4, 1e-4, 1e-4, 0.5e-4], rel=2e-3)


def test_final_decay_factor_is_flat_then_linear() -> None:
    assert final_decay_factor(0.3, 0.0) == 1.0
    assert final_decay_factor(0.7, 0.25) == 1.0
    assert final_decay_factor(0.875, 0.25) == pytest.approx(0.5)
    assert final_decay_factor(1.0, 0.25) == 0.0


def test_final_decay_fraction_outside_zero_to_one_is_refused(
    tmp_path: Path, dataset: Path
) -> None:
    config = merge_config(TINY, {'train': {'final_decay_fraction': 1.0}})
    with pytest.raises(InputError, match='final_decay_fraction'):
        train(config, options(tmp_path / 'run', dataset, max_steps=1, val_pairs=0))


def test_weight_average_follows_the_warmed_up_decay() -> None:
    model = ROPNet(TINY_MODEL)
    first = [p.detach().clone() for p in model.parameters()]
    average = WeightAverage(model, decay=0.5)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    average.update()  # decay min(0.5, 1 / 10)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    average.update()  # decay min(0.5, 2 / 11)
    held = dict(average.model().named_parameters())
    for (name, p), start in zip(model.named_parameters(), first):
        after_one = 0.1 * start + 0.9 * (start + 1.0)
        expected = 2 / 11 * after_one + 9 / 11 * (start + 2.0)
        assert torch.allclose(held[name], expected, atol=1e-6), name
    assert average.updates == 2


def test_moving_average_is_validated_written_and_resumed_exactly(
    tmp_path: Path, dataset: Path
) -> None:
    config = merge_config(TINY, {'train': {'ema_decay': 0.9}})
    train(config, options(tmp_path / 'whole', dataset, max_steps=4))
    train(config, options(tmp_path / 'split', dataset, max_steps=2))
    train(config, options(tmp_path / 'split', dataset, max_steps=4, resume=True))

    rows = read_csv(tmp_path / 'whole' / 'val_log.csv')
    assert len(rows) == 1 and 0.0 <= float(rows[0]['ema_error_r_mean']) <= 180.0
    assert 0.0 <= float(rows[0]['ema_overlap_precision_cg']) <= 1.0
    average = load_model(tmp_path / 'whole' / 'last_ema.pt')
    weights = load_model(tmp_path / 'whole' / 'last.pt')
    assert weights_digest(average) != weights_digest(weights)
    # The average is part of the training state: a resumed run ends with the same one.
    assert weights_digest(load_model(tmp_path / 'split' / 'last_ema.pt')) == weights_digest(
        average
    )
    _, _, extra = load_checkpoint(tmp_path / 'whole' / 'last_ema.pt')
    assert (extra['global_step'], extra['ema_updates']) == (4, 4)


def test_no_moving_average_leaves_its_columns_empty(tmp_path: Path, dataset: Path) -> None:
    train(TINY, options(tmp_path / 'run', dataset, max_steps=3))
    rows = read_csv(tmp_path / 'run' / 'val_log.csv')
    assert rows[0]['ema_error_r_mean'] == ''
    assert not (tmp_path / 'run' / 'last_ema.pt').exists()


def test_ema_decay_outside_zero_to_one_is_refused(tmp_path: Path, dataset: Path) -> None:
    config = merge_config(TINY, {'train': {'ema_decay': 1.0}})
    with pytest.raises(InputError, match='ema_decay'):
        train(config, options(tmp_path / 'run', dataset, max_steps=1, val_pairs=0))


def test_rotation_curriculum_reposes_the_source_with_a_smaller_rotation(dataset: Path) -> None:
    shapes = load_split(dataset, 'train')
    pairs = PairDataset(shapes, dataclasses.replace(TINY.pairs, noise=False), train=False)
    batch = default_collate([pairs[0], pairs[1]])
    scaled = scale_pair_rotations(batch, 0.25)
    angle = geometry.rotmat_to_quat(batch['T_gt'][:, :3, :3].double())[:, 3].acos()
    new_angle = geometry.rotmat_to_quat(scaled['T_gt'][:, :3, :3].double())[:, 3].acos()
    torch.testing.assert_close(new_angle, 0.25 * angle, atol=1e-5, rtol=0)
    # Every source point lands where it did: same target, translation and overlap labels.
    torch.testing.assert_close(
        geometry.transform_points(scaled['T_gt'], scaled['src'][..., :3]),
        geometry.transform_points(batch['T_gt'], batch['src'][..., :3]),
        atol=1e-5,
        rtol=0,
    )
    torch.testing.assert_close(
        geometry.transform_normals(scaled['T_gt'][:, :3, :3], scaled['src'][..., 3:]),
        geometry.transform_normals(batch['T_gt'][:, :3, :3], batch['src'][..., 3:]),
        atol=1e-5,
        rtol=0,
    )
    for key in ('tgt', 'overlap_src', 'overlap_tgt'):
        assert torch.equal(scaled[key], batch[key])
    torch.testing.assert_close(scaled['T_gt'][:, :3, 3], batch['T_gt'][:, :3, 3])
    assert torch.equal(scale_pair_rotations(batch, 1.0)['src'], batch['src'])
    with pytest.raises(InputError, match='rotation scale'):
        scale_pair_rotations(batch, 1.5)


def test_rotation_curriculum_grows_linearly_to_the_full_rotation(
    tmp_path: Path, dataset: Path
) -> None:
    config = merge_config(
        TINY, {'train': {'rotation_curriculum_steps': 4, 'rotation_curriculum_start': 0.2}}
    )
    train(config, options(tmp_path / 'run', dataset, max_steps=6, val_pairs=0))
    rows = read_csv(tmp_path / 'run' / 'train_log.csv')
    assert [float(r['rot_scale']) for r in rows] == pytest.approx([0.2, 0.4, 0.6, 0.8, 1, 1])
    with pytest.raises(InputError, match='rotation_curriculum_start'):
        train(
            merge_config(TINY, {'train': {'rotation_curriculum_start': 2.0}}),
            options(tmp_path / 'bad', dataset, max_steps=1),
        )


def test_fewer_points_early_then_the_full_count_mid_epoch(tmp_path: Path, dataset: Path) -> None:
    config = merge_config(TINY, {'train': {'early_num_points': 32, 'early_steps': 2}})
    train(config, options(tmp_path / 'run', dataset, max_steps=5, val_pairs=0))
    rows = read_csv(tmp_path / 'run' / 'train_log.csv')
    early = crop_count(dataclasses.replace(TINY.pairs, num_points=32))
    full = crop_count(TINY.pairs)
    # The switch falls inside epoch 0 (3 steps per epoch): the epoch goes on at full size.
    assert [(int(r['points']), int(r['epoch'])) for r in rows] == [
        (early, 0),
        (early, 0),
        (full, 0),
        (full, 1),
        (full, 1),
    ]
    with pytest.raises(InputError, match='early_steps and train.early_num_points'):
        train(
            merge_config(TINY, {'train': {'early_steps': 2}}),
            options(tmp_path / 'bad', dataset, max_steps=1),
        )


def test_cg_first_steps_leave_the_transformer_untouched(tmp_path: Path, dataset: Path) -> None:
    train(TINY, options(tmp_path / 'first', dataset, max_steps=1, val_pairs=0))
    source = load_model(tmp_path / 'first' / 'last.pt').state_dict()
    config = merge_config(TINY, {'train': {'cg_first_steps': 2}})
    run = tmp_path / 'cg_first'
    train(
        config,
        options(run, dataset, max_steps=2, val_pairs=0, init_from=tmp_path / 'first' / 'last.pt'),
    )
    rows = read_csv(run / 'train_log.csv')
    assert [float(r['fin']) for r in rows] == [0.0, 0.0]
    assert all(float(r['init']) > 0 for r in rows)
    after = load_model(run / 'last.pt').state_dict()
    assert all(torch.equal(after[k], v) for k, v in source.items() if k.startswith('transformer.'))
    assert any(not torch.equal(after[k], v) for k, v in source.items() if k.startswith('cg.'))
    # Then the whole network trains with the paper's losses.
    train(config, options(run, dataset, max_steps=3, val_pairs=0, resume=True))
    rows = read_csv(run / 'train_log.csv')
    assert len(rows) == 3 and float(rows[-1]['fin']) > 0
    final = load_model(run / 'last.pt').state_dict()
    assert any(
        not torch.equal(final[k], v)
        for k, v in source.items()
        if k.startswith('transformer.') and v.is_floating_point()
    )


def test_bf16_similarity_loss_and_fewer_training_points(tmp_path: Path, dataset: Path) -> None:
    # The choices of config/train.yaml: bf16 autocast and the dense similarity term.
    config = merge_config(TINY, {'train': {'bf16': True}, 'loss': {'weight_similarity': 1.0}})
    summary = train(config, options(tmp_path / 'run', dataset, max_steps=3, num_points=32))
    rows = read_csv(tmp_path / 'run' / 'train_log.csv')
    assert all(math.isfinite(float(r['total'])) and r['skipped'] == '0' for r in rows)
    assert all(float(r['sim']) > 0 for r in rows)
    # The step's parts are logged and add up to no more than the whole step.
    parts = ('forward_s', 'backward_s', 'update_s')
    assert all(
        all(float(r[p]) > 0 for p in parts)
        and sum(float(r[p]) for p in parts) <= float(r['step_time_s'])
        for r in rows
    )
    assert math.isfinite(summary.last_val['error_r_mean'])
    record = yaml.safe_load((tmp_path / 'run' / 'config.yaml').read_text())
    assert record['run']['train_num_points'] == 32 and record['pairs']['num_points'] == 64
