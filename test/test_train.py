"""ropnet-train: the best checkpoint and validation log, the recipe and YAML overrides, exported
and averaged weights, starting from trained weights, the CLI and torchrun DDP.

Resuming and clean stops are tested in ``test_train_resume``, the schedules (warm-up, decay,
moving average, curricula) in ``test_train_schedule``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from tiny_training import TINY, TINY_MODEL, options, read_csv, tiny_yaml
from torch.utils.data import default_collate

from ropnet_core.checkpoint import load_checkpoint, load_model, save_checkpoint
from ropnet_core.data.modelnet import load_split
from ropnet_core.data.pairs import PairDataset
from ropnet_core.errors import CheckpointError, InputError
from ropnet_core.inference import predict, summarise_predictions
from ropnet_core.model import ROPNet
from ropnet_core.training import (
    VALIDATION_SEED,
    ExperimentConfig,
    average_weights,
    export_weights,
    load_yaml_overrides,
    main,
    merge_config,
    train,
    weights_digest,
)
from ropnet_core.training.schedule import check_schedule


def test_best_checkpoint_validation_log_and_config_record(tmp_path: Path, dataset: Path) -> None:
    run = tmp_path / 'run'
    summary = train(TINY, options(run, dataset, max_steps=6, tensorboard=True, checkpoint_every=1))
    assert summary.stop_reason == 'max_steps' and summary.epoch == 2
    rows = read_csv(run / 'val_log.csv')
    assert [r['epoch'] for r in rows] == ['0', '1']
    errors = [float(r['error_r_mean']) for r in rows]
    assert summary.best_error_r == pytest.approx(min(errors), rel=1e-5)
    for row in rows:
        assert 0.0 <= float(row['overlap_precision_cg']) <= 1.0
        assert float(row['recall_5deg']) in (0.0, 0.5, 1.0)
    _, _, best = load_checkpoint(run / 'best.pt')
    assert best['val']['error_r_mean'] == pytest.approx(min(errors), rel=1e-5)
    assert best['epoch'] == 1 + int(np.argmin(errors))
    assert list((run / 'tensorboard').glob('events.out.tfevents.*'))
    # config.yaml is the effective config; read back it reproduces the run's config.
    record = yaml.safe_load((run / 'config.yaml').read_text())
    assert record['run']['val_pairs'] == 2
    assert merge_config(ExperimentConfig(), load_yaml_overrides(run / 'config.yaml')) == TINY
    assert json.loads((run / 'summary.json').read_text())['global_step'] == 6


def test_validation_runs_on_fixed_noisy_random_frame_pairs_of_the_training_categories(
    tmp_path: Path, dataset: Path
) -> None:
    one_epoch = merge_config(TINY, {'train': {'epochs': 1}})
    summary = train(one_epoch, options(tmp_path / 'run', dataset))
    # Recompute by hand: test shapes of the training categories (TO), noisy pairs in random
    # world frames of a fixed seed; the held-out categories are never looked at.
    shapes = load_split(dataset, 'test', categories='unseen_train', symmetric='TO')
    pairs = PairDataset(
        shapes,
        dataclasses.replace(TINY.pairs, noise=True, random_frame=True),
        train=False,
        seed=VALIDATION_SEED,
    )
    batch = default_collate([pairs[0], pairs[1]])
    expected = summarise_predictions(
        predict(load_model(tmp_path / 'run' / 'last.pt'), [batch], torch.device('cpu'))
    )
    for key in (
        'count',
        'error_r_mean',
        'error_t_mean',
        'mae_r_mean',
        'recall_5deg',
        'overlap_precision_cg',
        'overlap_precision_tfmr',
    ):
        assert summary.last_val[key] == pytest.approx(expected[key], rel=1e-5), key


def test_the_training_recipe_in_config_is_a_valid_experiment() -> None:
    recipe = Path(__file__).resolve().parents[1] / 'config' / 'train.yaml'
    config = merge_config(ExperimentConfig(), load_yaml_overrides(recipe))
    check_schedule(config.train)
    assert config != ExperimentConfig()


def test_yaml_overrides_are_checked(tmp_path: Path) -> None:
    bad = tmp_path / 'bad.yaml'
    bad.write_text('train:\n  learning_rate: 0.1\n')
    with pytest.raises(InputError, match='unknown keys'):
        merge_config(TINY, load_yaml_overrides(bad))
    bad.write_text('- a list\n')
    with pytest.raises(InputError, match='mapping of sections'):
        load_yaml_overrides(bad)
    with pytest.raises(InputError, match='does not exist'):
        load_yaml_overrides(tmp_path / 'missing.yaml')


def test_export_weights_drops_the_training_state(tmp_path: Path, dataset: Path) -> None:
    train(TINY, options(tmp_path / 'run', dataset, max_steps=3))
    exported = export_weights(tmp_path / 'run' / 'best.pt', tmp_path / 'best_fp16.pt')
    _, config, extra = load_checkpoint(exported)
    assert config == TINY_MODEL and 'optimizer' not in extra and 'rng' not in extra
    assert extra['val']['count'] == 2
    assert exported.stat().st_size < (tmp_path / 'run' / 'best.pt').stat().st_size / 3
    model = load_model(exported)
    reference = load_model(tmp_path / 'run' / 'best.pt')
    for name, tensor in model.state_dict().items():
        assert torch.allclose(tensor, reference.state_dict()[name], rtol=1e-3, atol=1e-4)
    three = export_weights(tmp_path / 'run' / 'best.pt', tmp_path / 'three.pt', test_iterations=3)
    _, config, extra = load_checkpoint(three)
    assert config.tfmr.iters_test == 3 and config.tfmr.iters_train == TINY_MODEL.tfmr.iters_train
    assert extra['config']['model']['tfmr']['iters_test'] == 3
    src = torch.rand(1, 64, 6)
    output = load_model(three).eval()(src, src)
    assert len(output.transforms) == 4  # T0 and one per iteration
    with pytest.raises(InputError, match='test_iterations'):
        export_weights(tmp_path / 'run' / 'best.pt', tmp_path / 'zero.pt', test_iterations=0)


def test_average_weights_is_the_mean_of_the_checkpoints(tmp_path: Path) -> None:
    torch.manual_seed(0)
    first, second = ROPNet(TINY_MODEL), ROPNet(TINY_MODEL)
    save_checkpoint(tmp_path / 'a.pt', first)
    save_checkpoint(tmp_path / 'b.pt', second)
    averaged = load_model(
        average_weights([tmp_path / 'a.pt', tmp_path / 'b.pt'], tmp_path / 'soup.pt', half=False)
    )
    floats = [k for k, v in first.state_dict().items() if v.is_floating_point()]
    assert any(not torch.equal(first.state_dict()[k], second.state_dict()[k]) for k in floats)
    for key in floats:
        expected = (first.state_dict()[key] + second.state_dict()[key]) / 2
        assert torch.allclose(averaged.state_dict()[key], expected, atol=1e-6)
    _, _, extra = load_checkpoint(tmp_path / 'soup.pt')
    assert extra['averaged'] == 2


def test_average_weights_refuses_one_checkpoint_or_two_architectures(tmp_path: Path) -> None:
    save_checkpoint(tmp_path / 'a.pt', ROPNet(TINY_MODEL))
    with pytest.raises(InputError, match='two or more'):
        average_weights([tmp_path / 'a.pt'], tmp_path / 'soup.pt')
    wider = dataclasses.replace(
        TINY_MODEL, tfmr=dataclasses.replace(TINY_MODEL.tfmr, attention_channels=32)
    )
    save_checkpoint(tmp_path / 'b.pt', ROPNet(wider))
    with pytest.raises(CheckpointError, match='another model config'):
        average_weights([tmp_path / 'a.pt', tmp_path / 'b.pt'], tmp_path / 'soup.pt')
    assert not (tmp_path / 'soup.pt').exists()


def test_init_from_starts_a_fresh_run_from_trained_weights(tmp_path: Path, dataset: Path) -> None:
    train(TINY, options(tmp_path / 'first', dataset, max_steps=3))
    source = load_model(tmp_path / 'first' / 'last.pt')
    fine = merge_config(TINY, {'train': {'lr': 5e-5}})
    train(
        fine,
        options(tmp_path / 'fine', dataset, max_steps=1, init_from=tmp_path / 'first' / 'last.pt'),
    )
    rows = read_csv(tmp_path / 'fine' / 'train_log.csv')
    assert [int(r['global_step']) for r in rows] == [1]
    assert float(rows[0]['lr']) == pytest.approx(5e-5)
    tuned = load_model(tmp_path / 'fine' / 'last.pt')
    moved = [
        not torch.equal(tuned.state_dict()[k], v)
        for k, v in source.state_dict().items()
        if v.is_floating_point()
    ]
    # One small step away from the source weights, not from a random initialisation.
    assert any(moved)
    gap = max(
        (tuned.state_dict()[k] - v).abs().max().item()
        for k, v in source.state_dict().items()
        if v.is_floating_point()
    )
    assert gap < 1e-2


def test_cli_trains_and_resumes_with_the_stored_config(
    tmp_path: Path, dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tiny_yaml(tmp_path / 'tiny.yaml')
    run = tmp_path / 'run'
    common = [
        '--data',
        str(dataset),
        '--run-dir',
        str(run),
        '--val-pairs',
        '1',
        '--no-progress',
        '--no-tensorboard',
        '--no-compile',
        '--device',
        'cpu',
    ]
    assert (
        main(
            common
            + ['--config', str(config), '--max-steps', '1', '--lr', '3e-4', '--workers', '1']
        )
        == 0
    )
    # Resuming needs no --config: the checkpoint's config (and the lr flag) carry over.
    assert main(common + ['--resume', '--max-steps', '2', '--workers', '0']) == 0
    rows = read_csv(run / 'train_log.csv')
    assert [float(r['lr']) for r in rows] == pytest.approx([3e-4, 3e-4])
    _, model_config, _ = load_checkpoint(run / 'last.pt')
    assert model_config == TINY_MODEL

    assert main(common + ['--config', str(tmp_path / 'nope.yaml')]) == 2
    assert 'nope.yaml does not exist' in capsys.readouterr().err
    assert (
        main(
            [
                '--data',
                str(tmp_path / 'no_data'),
                '--run-dir',
                str(tmp_path / 'r2'),
                '--config',
                str(config),
                '--device',
                'cpu',
                '--no-progress',
            ]
        )
        == 2
    )
    assert 'dataset folder does not exist' in capsys.readouterr().err


@pytest.mark.slow
def test_torchrun_two_cpu_ranks_end_with_identical_weights(tmp_path: Path, dataset: Path) -> None:
    config = tiny_yaml(tmp_path / 'tiny.yaml')
    run = tmp_path / 'ddp'
    env = dict(os.environ, OMP_NUM_THREADS='1')
    command = [
        sys.executable,
        '-m',
        'torch.distributed.run',
        '--standalone',
        '--nproc-per-node',
        '2',
        '-m',
        'ropnet_core.training',
        '--data',
        str(dataset),
        '--run-dir',
        str(run),
        '--config',
        str(config),
        '--max-steps',
        '3',
        '--val-pairs',
        '2',
        '--workers',
        '0',
        '--device',
        'cpu',
        '--no-progress',
        '--no-tensorboard',
        '--no-compile',
    ]
    result = subprocess.run(
        command, env=env, capture_output=True, text=True, timeout=180, check=False
    )
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((run / 'summary.json').read_text())
    assert summary['world_size'] == 2
    digests = summary['rank_weight_digests']
    assert len(digests) == 2 and digests[0] == digests[1]
    # Each rank sees half of the 6 shapes: 2 steps per epoch, so step 3 is in epoch 1.
    rows = read_csv(run / 'train_log.csv')
    assert [r['epoch'] for r in rows] == ['0', '0', '1']
    # The weights rank 0 saved are the weights every rank ended with.
    assert weights_digest(load_model(run / 'last.pt')) == digests[0]
    _, _, extra = load_checkpoint(run / 'last.pt')
    assert extra['world_size'] == 2 and len(extra['rng']) == 2


def test_init_partial_copies_the_matching_tensors_of_another_width(
    tmp_path: Path, dataset: Path
) -> None:
    train(TINY, options(tmp_path / 'narrow', dataset, max_steps=1))
    narrow = load_model(tmp_path / 'narrow' / 'last.pt').state_dict()
    wider = merge_config(
        TINY, {'model': {'tfmr': {'attention_channels': 2 * TINY.model.tfmr.attention_channels}}}
    )
    with pytest.raises(CheckpointError, match='different model config'):
        train(
            wider,
            options(
                tmp_path / 'strict',
                dataset,
                max_steps=1,
                init_from=tmp_path / 'narrow' / 'last.pt',
            ),
        )
    with pytest.raises(InputError, match='--init-partial needs --init-from'):
        train(wider, options(tmp_path / 'none', dataset, max_steps=1, init_partial=True))
    fine = merge_config(wider, {'train': {'lr': 1e-9}})
    train(
        fine,
        options(
            tmp_path / 'wide',
            dataset,
            max_steps=1,
            init_from=tmp_path / 'narrow' / 'last.pt',
            init_partial=True,
        ),
    )
    wide = load_model(tmp_path / 'wide' / 'last.pt').state_dict()
    same = [k for k, v in wide.items() if k in narrow and narrow[k].shape == v.shape]
    other = [k for k in wide if k not in same]
    assert any(k.startswith('cg.') for k in same) and other
    # With a vanishing learning rate the copied tensors stay the narrow run's.
    for name in same:
        if wide[name].is_floating_point():
            assert torch.allclose(wide[name], narrow[name], atol=1e-6), name
