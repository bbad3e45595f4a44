"""ropnet-train: resume equals an uninterrupted run, clean stops, logs, CLI, torchrun DDP."""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from torch.utils.data import default_collate

from ropnet_core import geometry
from ropnet_core.checkpoint import load_checkpoint, load_model, save_checkpoint
from ropnet_core.config import (
    CGConfig,
    ModelConfig,
    PairConfig,
    TFMRConfig,
    TrainConfig,
    config_to_dict,
)
from ropnet_core.data.modelnet import load_split, write_split
from ropnet_core.data.pairs import PairDataset, crop_count
from ropnet_core.data.procedural import family_names, generate_shape
from ropnet_core.engine import predict, summarise_predictions
from ropnet_core.errors import CheckpointError, DatasetError, InputError
from ropnet_core.model import ROPNet
from ropnet_core.training import (
    VALIDATION_SEED,
    ExperimentConfig,
    RunOptions,
    SignalStop,
    StepResult,
    WeightAverage,
    average_weights,
    export_weights,
    final_decay_factor,
    load_yaml_overrides,
    main,
    merge_config,
    prefetch,
    scale_pair_rotations,
    train,
    weights_digest,
)
from ropnet_core.training.schedule import check_schedule

TINY_MODEL = ModelConfig(
    cg=CGConfig(
        encoder_channels=(8, 16),
        transform_decoder_channels=(16, 7),
        overlap_decoder_channels=(16, 2),
    ),
    tfmr=TFMRConfig(
        num_neighbors=8,
        local_channels=(8, 16),
        attention_channels=16,
        num_attention_blocks=1,
        group_norm_groups=4,
        top_n1=32,
    ),
)
TINY = ExperimentConfig(
    model=TINY_MODEL, pairs=PairConfig(num_points=64), train=TrainConfig(batch_size=2, epochs=3)
)
"""Two categories for training, two held out; 6 training shapes make 3 steps per epoch."""


def write_tiny_dataset(root: Path) -> Path:
    """Six training shapes (categories 0, 1), test shapes of 2, 3 (held out) and 0, 1."""
    names = family_names()[:4]

    def shapes(labels: list[int], seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        made = [
            generate_shape(names[label], np.random.default_rng([seed, i]))
            for i, label in enumerate(labels)
        ]
        return (
            np.stack([p[:128] for p, _ in made]),
            np.stack([n[:128] for _, n in made]),
            np.array(labels),
        )

    write_split(root, 'train', *shapes([0, 1, 0, 1, 0, 1], 0), names)
    write_split(root, 'test', *shapes([2, 3, 2, 3, 0, 1], 1), names)
    return root


def tiny_yaml(path: Path, config: ExperimentConfig = TINY) -> Path:
    """``config`` as a YAML file for ``--config``."""
    path.write_text(yaml.safe_dump(config_to_dict(config)))
    return path


@pytest.fixture(scope='module')
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp('tiny_modelnet'))


def options(run_dir: Path, data: Path, **kwargs: object) -> RunOptions:
    defaults = {
        'data_dir': data,
        'val_pairs': 2,
        'checkpoint_every': 0,
        'progress': False,
        'tensorboard': False,
    }
    defaults.update(kwargs)
    return RunOptions(run_dir=run_dir, **defaults)  # type: ignore[arg-type]


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline='') as handle:
        return list(csv.DictReader(handle))


def test_two_steps_then_resume_equals_uninterrupted_run(tmp_path: Path, dataset: Path) -> None:
    whole = train(TINY, options(tmp_path / 'whole', dataset, max_steps=4))
    first = train(TINY, options(tmp_path / 'split', dataset, max_steps=2))
    assert (first.stop_reason, first.global_step, first.epoch) == ('max_steps', 2, 0)
    _, _, extra = load_checkpoint(tmp_path / 'split' / 'last.pt')
    assert (extra['epoch'], extra['step_in_epoch'], extra['global_step']) == (0, 2, 2)

    resumed = train(TINY, options(tmp_path / 'split', dataset, max_steps=4, resume=True))

    # Four steps cross the epoch end (3 steps per epoch): validation and a scheduler step too.
    assert (resumed.global_step, resumed.epoch) == (whole.global_step, whole.epoch) == (4, 1)
    state_whole, _, extra_whole = load_checkpoint(tmp_path / 'whole' / 'last.pt')
    state_split, _, extra_split = load_checkpoint(tmp_path / 'split' / 'last.pt')
    for name, tensor in state_whole.items():
        assert torch.equal(tensor, state_split[name]), name
    assert resumed.rank_weight_digests == whole.rank_weight_digests
    adam_whole = extra_whole['optimizer']['state']
    adam_split = extra_split['optimizer']['state']
    assert all(
        torch.equal(adam_whole[i]['exp_avg_sq'], adam_split[i]['exp_avg_sq']) for i in adam_whole
    )
    assert extra_whole['scheduler'] == extra_split['scheduler']

    def metrics(values: dict[str, float]) -> dict[str, float]:
        return {k: v for k, v in values.items() if not k.startswith('time_s')}

    assert metrics(resumed.last_val) == metrics(whole.last_val)

    # The logs of the split run read like those of the uninterrupted one.
    log_whole = read_csv(tmp_path / 'whole' / 'train_log.csv')
    log_split = read_csv(tmp_path / 'split' / 'train_log.csv')
    assert [r['global_step'] for r in log_split] == ['1', '2', '3', '4']
    assert [r['total'] for r in log_split] == [r['total'] for r in log_whole]
    # Cosine annealing steps once per epoch: epoch 1 runs at lr (1 + cos(pi / 40)) / 2.
    assert float(log_whole[3]['lr']) == pytest.approx(
        1e-4 * (1 + math.cos(math.pi / 40)) / 2, rel=1e-5
    )
    assert float(log_whole[2]['lr']) == pytest.approx(1e-4)


def test_prefetched_batches_train_exactly_like_batches_made_in_the_loop(
    tmp_path: Path, dataset: Path
) -> None:
    # 4 steps cross an epoch end, so a prefetch thread ends and another starts.
    inline = train(TINY, options(tmp_path / 'inline', dataset, max_steps=4))
    ahead = train(TINY, options(tmp_path / 'ahead', dataset, max_steps=4, prefetch=True))
    assert ahead.rank_weight_digests == inline.rank_weight_digests
    assert not any(t.name == 'ropnet-prefetch' for t in threading.enumerate())
    log = read_csv(tmp_path / 'ahead' / 'train_log.csv')
    assert [r['total'] for r in log] == [
        r['total'] for r in read_csv(tmp_path / 'inline' / 'train_log.csv')
    ]


def test_prefetch_keeps_the_order_and_raises_where_the_items_failed() -> None:
    assert list(prefetch(range(40), lambda x: 2 * x, depth=3)) == [2 * i for i in range(40)]

    def items():
        yield 1
        yield 2
        raise DatasetError('broken shape file')

    got = []
    with pytest.raises(DatasetError, match='broken shape file'):
        got.extend(prefetch(items()))  # keeps what came before the error
    assert got == [1, 2]
    with pytest.raises(InputError, match='depth'):
        next(prefetch(range(3), depth=0))


def test_leaving_a_prefetch_loop_early_stops_its_thread() -> None:
    made: list[int] = []

    def endless():
        for i in itertools.count():
            made.append(i)
            yield i

    values = prefetch(endless(), depth=2)
    assert next(values) == 0
    values.close()
    assert not any(t.name == 'ropnet-prefetch' for t in threading.enumerate())
    assert len(made) <= 5  # the queue bounds how far it ran ahead


def test_resume_rewinds_logs_written_after_the_checkpoint(tmp_path: Path, dataset: Path) -> None:
    run = tmp_path / 'run'
    train(TINY, options(run, dataset, max_steps=2))
    # A crash after logging step 3 but before its checkpoint: the row must not repeat.
    with (run / 'train_log.csv').open('a') as handle:
        handle.write('3,0,0.0001,9,9,9,9,0,1,0,0.1,0\n')
    train(TINY, options(run, dataset, max_steps=3, resume=True))
    rows = read_csv(run / 'train_log.csv')
    assert [r['global_step'] for r in rows] == ['1', '2', '3']
    assert rows[2]['total'] != '9'


def test_time_budget_stops_cleanly_with_a_checkpoint(tmp_path: Path, dataset: Path) -> None:
    run = tmp_path / 'run'
    summary = train(TINY, options(run, dataset, time_budget_min=0.0))
    assert (summary.stop_reason, summary.global_step) == ('time_budget', 1)
    _, _, extra = load_checkpoint(run / 'last.pt')
    assert (extra['global_step'], extra['step_in_epoch']) == (1, 1)
    # The next invocation picks the run up where it stopped.
    again = train(TINY, options(run, dataset, time_budget_min=0.0, resume=True))
    assert again.global_step == 2


def test_a_stop_request_ends_the_step_in_progress_and_resumes_exactly(
    tmp_path: Path, dataset: Path
) -> None:
    whole = train(TINY, options(tmp_path / 'whole', dataset, max_steps=4))
    stop = threading.Event()
    steps_seen: list[int] = []

    def request_a_stop_at_step_2(global_step: int, result: StepResult) -> None:
        steps_seen.append(global_step)
        assert math.isfinite(result.losses['total'])
        if global_step == 2:
            stop.set()  # what SignalStop does on Ctrl-C, here as step 2 ends

    run = tmp_path / 'run'
    stopped = train(
        TINY, options(run, dataset, max_steps=4), stop, on_step=request_a_stop_at_step_2
    )
    assert (stopped.stop_reason, stopped.global_step) == ('interrupted', 2)
    assert steps_seen == [1, 2]
    _, _, extra = load_checkpoint(run / 'last.pt')
    assert (extra['global_step'], extra['step_in_epoch']) == (2, 2)
    assert json.loads((run / 'summary.json').read_text())['stop_reason'] == 'interrupted'
    resumed = train(TINY, options(run, dataset, max_steps=4, resume=True))
    assert resumed.rank_weight_digests == whole.rank_weight_digests


def test_signal_stop_sets_its_event_once_then_aborts_and_restores_the_handlers() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with SignalStop() as stopper:
        assert not stopper.event.is_set()
        signal.raise_signal(signal.SIGTERM)
        assert stopper.event.is_set() and stopper.signum == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGTERM)
    assert signal.getsignal(signal.SIGTERM) is before


def test_signal_stop_leaves_an_ignored_sigint_ignored() -> None:
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with SignalStop():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            signal.raise_signal(signal.SIGINT)  # ignored: no stop, no exception
    finally:
        signal.signal(signal.SIGINT, before)


HEAR_SIGINT_THEN_TRAIN = (
    'import runpy, signal; signal.signal(signal.SIGINT, signal.SIG_DFL); '
    "runpy.run_module('ropnet_core.training', run_name='__main__')"
)
"""``ropnet-train`` with SIGINT's default disposition, whatever the test runner was started with
(a job a non-interactive shell put in the background starts with SIGINT ignored)."""


@pytest.mark.parametrize(
    ('signum', 'workers'),
    [(signal.SIGTERM, 0), (signal.SIGINT, 1)],
    ids=['sigterm', 'ctrl-c-to-the-group-with-a-worker'],
)
def test_a_signal_stops_the_cli_with_a_checkpoint_of_the_last_step(
    tmp_path: Path, dataset: Path, signum: signal.Signals, workers: int
) -> None:
    config = tiny_yaml(
        tmp_path / 'tiny.yaml',
        dataclasses.replace(TINY, train=TrainConfig(batch_size=2, epochs=100000)),
    )
    run = tmp_path / 'run'
    command = [
        sys.executable,
        '-c',
        HEAR_SIGINT_THEN_TRAIN,
        '--data',
        str(dataset),
        '--run-dir',
        str(run),
        '--config',
        str(config),
        '--val-pairs',
        '0',
        '--checkpoint-every',
        '0',
        '--workers',
        str(workers),
        '--device',
        'cpu',
        '--no-progress',
        '--no-tensorboard',
        '--no-compile',
    ]
    # A session of its own, so that the signal can go to the whole group, as Ctrl-C does.
    process = subprocess.Popen(
        command,
        env=dict(os.environ, OMP_NUM_THREADS='1'),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        log = run / 'train_log.csv'
        deadline = time.monotonic() + 120
        # The log is flushed at epoch ends (3 steps each): wait until training is under way.
        while not (log.is_file() and len(read_csv(log)) >= 3):
            assert process.poll() is None, process.communicate()[1][-3000:]
            assert time.monotonic() < deadline, 'training did not start'
            time.sleep(0.2)
        if signum == signal.SIGINT:
            os.killpg(process.pid, signum)
        else:
            process.send_signal(signum)
        _, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 128 + signum, stderr[-3000:]
    assert f'{signum.name}: stopping after the step in progress' in stderr
    summary = json.loads((run / 'summary.json').read_text())
    assert summary['stop_reason'] == 'interrupted'
    _, _, extra = load_checkpoint(run / 'last.pt')
    rows = read_csv(log)
    assert extra['global_step'] == summary['global_step'] == int(rows[-1]['global_step'])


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


def test_resume_with_another_model_config_is_refused(tmp_path: Path, dataset: Path) -> None:
    train(TINY, options(tmp_path / 'run', dataset, max_steps=1, val_pairs=0))
    other = merge_config(TINY, {'model': {'tfmr': {'top_n1': 16}}})
    with pytest.raises(CheckpointError, match='another model config'):
        train(other, options(tmp_path / 'run', dataset, max_steps=2, resume=True))


def test_a_new_run_never_overwrites_an_old_one(tmp_path: Path, dataset: Path) -> None:
    train(TINY, options(tmp_path / 'run', dataset, max_steps=1, val_pairs=0))
    with pytest.raises(InputError, match='already holds a run'):
        train(TINY, options(tmp_path / 'run', dataset, max_steps=2))


def test_resume_from_weights_only_checkpoint_is_refused(tmp_path: Path, dataset: Path) -> None:
    save_checkpoint(tmp_path / 'last.pt', ROPNet(TINY_MODEL))
    with pytest.raises(CheckpointError, match='no training state'):
        train(TINY, options(tmp_path, dataset, max_steps=1, resume=True))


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
