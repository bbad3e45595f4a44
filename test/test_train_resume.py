"""ropnet-train: resume equals an uninterrupted run, clean stops on a time budget, a request or a
signal, prefetched batches, and the runs it refuses to resume or overwrite.
"""

from __future__ import annotations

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

import pytest
import torch
from tiny_training import TINY, TINY_MODEL, options, read_csv, tiny_yaml

from ropnet_core.checkpoint import load_checkpoint, save_checkpoint
from ropnet_core.config import TrainConfig
from ropnet_core.errors import CheckpointError, DatasetError, InputError
from ropnet_core.model import ROPNet
from ropnet_core.training import SignalStop, StepResult, merge_config, prefetch, train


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


def _signalled_train_command(dataset: Path, run: Path, config: Path, workers: int) -> list[str]:
    """The ``ropnet-train`` command line of the signal test (in a child that hears SIGINT)."""
    return [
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


@pytest.mark.slow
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
    command = _signalled_train_command(dataset, run, config, workers)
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
