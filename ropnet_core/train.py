"""``ropnet-train``: train ROPNet with the paper's recipe; resumable, on CPU, GPU or torchrun.

The recipe is App. B's: Adam with learning rate 1e-4, batch 8, one TFMR iteration in training,
cosine annealing with warm restarts (first restart after 40, factor 2) over 600 epochs. The paper
calls the restart period "iterations"; here they are epochs and the scheduler steps once per
epoch, which makes the 600 epochs end exactly at a cycle's end (40 + 80 + 160 + 320). An optional
linear warm-up (``train.warmup_steps``) scales the learning rate over the first optimiser steps,
and an optional final linear decay (``train.final_decay_fraction``) over the last part of the run.

Data: the training split without the held-out categories (the paper's first 20 of ModelNet40;
``--train-categories all`` for all)
as RPMNet pairs, augmented and re-drawn every epoch; validation on a fixed set of pairs of the
test split's unseen categories, with noise, on total objects (TO), reporting the paper's metrics
and the overlap precision of the CG head at d = 0.05 after every epoch.

The run folder holds::

    config.yaml     effective config (model, loss, pairs, train) and a record of the run options
    last.pt         full training state: every --checkpoint-every steps, at each epoch end, on stop
    best.pt         the state at the epoch end with the lowest validation Error(R)
    train_log.csv   one row per optimiser step
    val_log.csv     one row per epoch
    tensorboard/    the same scalars for TensorBoard
    summary.json    where and why the run stopped

``--resume`` continues from ``RUN_DIR/last.pt`` (model, optimiser, scheduler, epoch and position
in it, RNG states, config) and starts a new run when there is none, so a session with a time cap
can run the same command again and again: ``--time-budget-min`` stops cleanly, checkpoint
written, when the budget is spent, and so does Ctrl-C or SIGTERM (at the end of the step in
progress; a second signal aborts at once, leaving the last checkpoint as it was). Under
``torchrun`` the run is data-parallel (DistributedDataParallel; gloo on CPU, nccl on GPU); rank 0
writes the logs and checkpoints.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import gc
import hashlib
import itertools
import json
import logging
import math
import os
import random
import signal
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, Sampler, Subset
from torch.utils.data.distributed import DistributedSampler
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from ropnet_core.atomic import atomic_open
from ropnet_core.checkpoint import load_checkpoint, load_model, save_checkpoint
from ropnet_core.config import (
    LossConfig,
    ModelConfig,
    PairConfig,
    TrainConfig,
    config_from_dict,
    config_to_dict,
)
from ropnet_core.data.modelnet import load_split
from ropnet_core.data.pairs import PairDataset
from ropnet_core.data.procedural import ensure_dataset
from ropnet_core.engine import (
    Predictions,
    StepResult,
    batch_to_device,
    predict,
    prefetch,
    resolve_device,
    scale_pair_rotations,
    summarise_predictions,
    train_step,
)
from ropnet_core.errors import CheckpointError, InputError, RopnetError
from ropnet_core.losses import ROPNetLoss
from ropnet_core.model import ROPNet, compile_network

if TYPE_CHECKING:
    from typing_extensions import Self

__all__ = [
    'VALIDATION_SEED',
    'ExperimentConfig',
    'RunOptions',
    'SignalStop',
    'TrainSummary',
    'average_weights',
    'build_parser',
    'config_from_args',
    'export_weights',
    'load_yaml_overrides',
    'main',
    'merge_config',
    'train',
    'weights_digest',
]

LOG = logging.getLogger('ropnet_core.train')

STATE_KIND = 'ropnet-train-state'
WEIGHTS_KIND = 'ropnet-weights'
"""``extra['kind']`` of a weights-only checkpoint (:func:`export_weights`, ``last_ema.pt``)."""
VALIDATION_SEED = 20240
"""Seed of the fixed validation pairs, independent of the training seed so runs compare."""
TRAIN_FIELDS = (
    'global_step',
    'epoch',
    'lr',
    'points',
    'rot_scale',
    'total',
    'fin',
    'init',
    'ol',
    'sim',
    'grad_norm',
    'skipped',
    'step_time_s',
    'data_time_s',
    'forward_s',
    'backward_s',
    'update_s',
)
"""Columns of ``train_log.csv``; ``points`` is the source points per cloud of the batch,
``rot_scale`` the rotation curriculum's angle scale (1 when it is off), ``data_time_s`` the wait
for the batch (0 when the loader keeps up), ``step_time_s`` the rest of the step, of which
``forward_s`` (forward and loss), ``backward_s`` and ``update_s`` (clipping and the optimiser)
are :func:`train_step`'s parts and the remainder is the loop's own work (moving the batch, the
curriculum, logging)."""
VAL_FIELDS = (
    'epoch',
    'global_step',
    'train_loss',
    'count',
    'error_r_mean',
    'error_r_median',
    'error_t_mean',
    'error_t_median',
    'mae_r_mean',
    'mae_t_mean',
    'recall_1deg',
    'recall_5deg',
    'overlap_precision_cg',
    'overlap_recall_cg',
    'overlap_precision_tfmr',
    'overlap_recall_tfmr',
    'time_s_mean',
    'lr',
    'ema_error_r_mean',
    'ema_error_r_median',
    'ema_error_t_mean',
    'ema_overlap_precision_cg',
)
"""Columns of ``val_log.csv``: the validation metrics of the weights, then (``ema_*``, empty
when ``train.ema_decay`` is 0) those of their moving average."""
EMA_NAME = 'last_ema.pt'
"""Weights-only checkpoint of the moving average, written beside ``last.pt``."""


@dataclass(frozen=True)
class ExperimentConfig:
    """Every config section of a training run; the YAML file has the same sections."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    pairs: PairConfig = field(default_factory=PairConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


@dataclass(frozen=True)
class RunOptions:
    """How one invocation runs; unlike :class:`ExperimentConfig` these may change on resume.

    Attributes:
        run_dir: folder of checkpoints and logs.
        data_dir: dataset root in the ModelNet40 HDF5 layout (``None``: the procedural dataset,
            generated if missing).
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.
        workers: DataLoader worker processes per rank (0: load in the training process).
        max_steps: stop after this many optimiser steps in total (across resumes).
        time_budget_min: stop, checkpoint written, once this much wall time (min) is spent
            (checked after each step; every invocation takes at least one step).
        val_pairs: validation pairs per epoch (0: no validation, no ``best.pt``).
        resume: continue from ``run_dir/last.pt`` when it exists.
        init_from: start a new run from these weights (fresh optimiser and schedule), e.g. to
            fine-tune at another point count or learning rate; ignored when resuming.
        init_partial: with ``init_from``, let its model config differ and copy only the
            tensors whose name and shape match (e.g. the CG module and the local features of
            a narrower transformer); the rest keep their random initialisation.
        checkpoint_every: write ``last.pt`` every this many steps (0: only at epoch ends).
        num_points: points per training cloud, overriding ``pairs.num_points`` for training only
            (validation keeps the config's value).
        train_categories: ``unseen_train`` (the categories not held out for the unseen-category
            test, the paper's first 20) or ``all``.
        progress: show a progress bar.
        tensorboard: write TensorBoard event files.
        compile: compile the CG module and the transformer with ``torch.compile`` (inductor):
            about 1.4x faster training steps on a CPU after a one-off compilation of about a
            minute (``benchmarks/profile_step.py --compile``); needs a C++ compiler on a CPU.
            Weights and checkpoints are unchanged by it.
        prefetch: make the next batch in a background thread during the step
            (:func:`ropnet_core.engine.prefetch`), off the critical path; the batches and hence
            the training are the same either way. Off by default: on this 2-core CPU, with both
            cores in the step, the thread hid the 15 ms of pair generation but slowed the step
            by more (interleaved A/B over 80 steps each: 622 / 600 ms with it, 612 / 582 ms
            without).
    """

    run_dir: Path
    data_dir: Path | None = None
    device: str = 'auto'
    workers: int = 0
    max_steps: int | None = None
    time_budget_min: float | None = None
    val_pairs: int = 256
    resume: bool = False
    init_from: Path | None = None
    init_partial: bool = False
    checkpoint_every: int = 200
    num_points: int | None = None
    train_categories: str = 'unseen_train'
    progress: bool = True
    tensorboard: bool = True
    compile: bool = False
    prefetch: bool = False


@dataclass(frozen=True)
class TrainSummary:
    """Where a run stopped.

    Attributes:
        stop_reason: ``epochs`` (all done), ``max_steps``, ``time_budget`` or ``interrupted``
            (the ``stop`` event of :func:`train` was set, e.g. by Ctrl-C or SIGTERM).
        global_step: optimiser steps taken in total.
        epoch: completed epochs.
        best_error_r: lowest validation mean Error(R) so far (deg; ``inf`` without validation).
        last_val: metrics of the last validation (empty if none ran).
        world_size: number of data-parallel ranks.
        rank_weight_digests: SHA-256 of every rank's final weights (all equal when healthy).
        last_checkpoint: path of ``last.pt``.
        best_checkpoint: path of ``best.pt`` or ``None`` if none was written.
    """

    stop_reason: str
    global_step: int
    epoch: int
    best_error_r: float
    last_val: dict[str, float]
    world_size: int
    rank_weight_digests: list[str]
    last_checkpoint: Path
    best_checkpoint: Path | None


# -- configuration ----------------------------------------------------------------------------


def _deep_merge(base: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), dict):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def merge_config(base: ExperimentConfig, overrides: Mapping[str, Any]) -> ExperimentConfig:
    """``base`` with a (partial) nested mapping on top, e.g. ``{'train': {'lr': 1e-3}}``.

    Raises:
        InputError: unknown sections or keys, or values of the wrong type.
    """
    return config_from_dict(ExperimentConfig, _deep_merge(config_to_dict(base), overrides))


def load_yaml_overrides(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a YAML config with the sections ``model``, ``loss``, ``pairs``, ``train``.

    A ``run`` section (the record ``ropnet-train`` writes into ``config.yaml``) is ignored, so a
    run's own config file can seed a new run.

    Raises:
        InputError: the file is missing, not YAML, or not a mapping of sections.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f'config file {path} does not exist')
    try:
        data = yaml.safe_load(path.read_text(encoding='utf-8'))
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise InputError(f'config file {path} is not valid YAML: {err}') from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(
            f'config file {path} must be a mapping of sections, got {type(data).__name__}'
        )
    data.pop('run', None)
    return data


def weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 over the names and exact bytes of a module's state dict."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


# -- distributed ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Distributed:
    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    owns_group: bool = False

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_name: str) -> _Distributed:
    """Join the process group that torchrun describes in the environment (if any)."""
    world_size = int(os.environ.get('WORLD_SIZE', '1'))
    if world_size <= 1:
        return _Distributed()
    rank = int(os.environ['RANK'])
    local_rank = int(os.environ.get('LOCAL_RANK', rank))
    if dist.is_initialized():
        return _Distributed(rank, local_rank, world_size, owns_group=False)
    use_cuda = device_name.startswith('cuda') or (
        device_name == 'auto' and torch.cuda.is_available()
    )
    if use_cuda:
        torch.cuda.set_device(local_rank)
    dist.init_process_group('nccl' if use_cuda else 'gloo')
    return _Distributed(rank, local_rank, world_size, owns_group=True)


# -- small helpers ----------------------------------------------------------------------------


class _SkipSampler(Sampler[int]):
    """The indices of a sampler after the first ``skip`` (resuming inside an epoch)."""

    def __init__(self, base: Sampler[int], skip: int) -> None:
        self.base = base
        self.skip = skip

    def __iter__(self) -> Iterator[int]:
        return itertools.islice(iter(self.base), self.skip, None)

    def __len__(self) -> int:
        return max(0, len(self.base) - self.skip)  # type: ignore[arg-type]


def _to_cpu(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: _to_cpu(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_to_cpu(v) for v in value)
    return value


def _rng_state() -> dict[str, Any]:
    """RNG states as plain data (tensors, ints, tuples), so they pass ``weights_only`` loading."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        'python': random.getstate(),
        'numpy': {
            'name': str(name),
            'keys': torch.from_numpy(keys.astype(np.int64)),
            'pos': int(pos),
            'has_gauss': int(has_gauss),
            'cached': float(cached),
        },
        'torch': torch.get_rng_state(),
        'cuda': torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def _set_rng_state(state: Mapping[str, Any]) -> None:
    version, internal, gauss = state['python']
    random.setstate((version, tuple(internal), gauss))
    np_state = state['numpy']
    np.random.set_state(
        (
            np_state['name'],
            np_state['keys'].numpy().astype(np.uint32),
            np_state['pos'],
            np_state['has_gauss'],
            np_state['cached'],
        )
    )
    torch.set_rng_state(state['torch'])
    if (
        state['cuda']
        and torch.cuda.is_available()
        and len(state['cuda']) == torch.cuda.device_count()
    ):
        torch.cuda.set_rng_state_all(state['cuda'])


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _write_text_atomic(path: Path, text: str) -> None:
    with atomic_open(path, 'w') as handle:
        handle.write(text)


def _background_worker(worker_id: int) -> None:
    """DataLoader worker set-up: one thread at the lowest priority, deaf to Ctrl-C.

    The workers share the machine with the training step's OpenMP threads; on a small CPU a
    worker at equal priority preempts one of them and the whole team waits for it (measured on
    2 cores: 675 ms per step with one such worker, 544 ms with none). A terminal's Ctrl-C
    reaches the whole process group; a worker that quit on it would break the clean stop of the
    main process (:class:`SignalStop`), which ends the workers itself.
    """
    del worker_id
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    with contextlib.suppress(OSError, AttributeError):
        os.nice(19)


def compile_model(model: ROPNet, device: torch.device) -> bool:
    """:func:`ropnet_core.model.compile_network` for training, with its log lines.

    Returns:
        Whether the modules were compiled (without a C++ compiler on a CPU a warning is logged
        and the model stays eager).
    """
    if not compile_network(model, device):
        LOG.warning(
            'no C++ compiler found (g++, c++, clang++ or $CXX): training eagerly, '
            'about 1.4x slower; install one or pass --no-compile to silence this'
        )
        return False
    LOG.info(
        'compiling the CG module and the transformer (torch.compile); the first steps '
        'of training and of validation take about a minute longer'
    )
    return True


def _copy_matching_weights(
    model: torch.nn.Module, source: torch.nn.Module
) -> tuple[list[str], list[str]]:
    """Copy into ``model`` every tensor of ``source`` with the same name and shape.

    Returns:
        ``(copied, kept)``: the names copied and the names of ``model`` left as they were.

    Raises:
        InputError: no tensor matches (the checkpoint is of another network altogether).
    """
    target = model.state_dict()
    offered = source.state_dict()
    copied = [k for k, v in target.items() if k in offered and offered[k].shape == v.shape]
    if not copied:
        raise InputError(
            '--init-partial: no tensor of the checkpoint matches this model in name and shape'
        )
    with torch.no_grad():
        for name in copied:
            target[name].copy_(offered[name])
    done = set(copied)
    return copied, [k for k in target if k not in done]


class _CsvLog:
    """Append-only CSV with a fixed header; on resume, rows past the resumed step are dropped
    (they were logged after the checkpoint that the run restarts from)."""

    def __init__(self, path: Path, fields: tuple[str, ...], keep_until_step: int | None) -> None:
        self.path = path
        self.fields = fields
        rows: list[dict[str, str]] = []
        if keep_until_step is not None and path.is_file():
            with path.open(newline='', encoding='utf-8') as handle:
                rows = [
                    row
                    for row in csv.DictReader(handle)
                    if row.get('global_step', '').isdigit()
                    and int(row['global_step']) <= keep_until_step
                ]
        self.handle = path.open('w', newline='', encoding='utf-8')
        self.writer = csv.DictWriter(self.handle, fieldnames=fields, extrasaction='ignore')
        self.writer.writeheader()
        self.writer.writerows(rows)
        self.handle.flush()

    def write(self, row: Mapping[str, Any]) -> None:
        self.writer.writerow(
            {k: (f'{v:.6g}' if isinstance(v, float) else v) for k, v in row.items()}
        )

    def flush(self) -> None:
        self.handle.flush()

    def close(self) -> None:
        self.handle.close()


class _WeightAverage:
    """Exponential moving average of a network's parameters (``train.ema_decay``).

    The average is kept in the parameters' dtype (fp32; bf16 autocast leaves them so) on the
    network's device; :meth:`model` returns an eager
    :class:`ROPNet` that holds it (for validation and ``last_ema.pt``).
    """

    def __init__(self, model: ROPNet, decay: float) -> None:
        self.source = model
        self.decay = decay
        self.updates = 0
        self.names = [name for name, _ in model.named_parameters()]
        self.params = [p for _, p in model.named_parameters()]
        self.average = [p.detach().clone() for p in self.params]
        self._model: ROPNet | None = None

    def update(self) -> None:
        """Move the average towards the current weights (after an optimiser step)."""
        decay = min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))
        with torch.no_grad():
            torch._foreach_lerp_(self.average, self.params, 1.0 - decay)
        self.updates += 1

    def model(self) -> ROPNet:
        """An eager network holding the average (buffers copied from the source)."""
        if self._model is None:
            self._model = ROPNet(self.source.config).to(self.average[0].device)
        state = dict(self.source.state_dict())
        state.update(zip(self.names, self.average))
        self._model.load_state_dict(state)
        return self._model

    def state_dict(self) -> dict[str, Any]:
        return {
            'updates': self.updates,
            'decay': self.decay,
            'average': {
                name: t.detach().cpu().clone() for name, t in zip(self.names, self.average)
            },
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        stored = state['average']
        missing = sorted(set(self.names) - set(stored))
        if missing:
            raise CheckpointError(
                f'the stored moving average lacks {len(missing)} parameters (first: {missing[0]})'
            )
        with torch.no_grad():
            for name, tensor in zip(self.names, self.average):
                tensor.copy_(stored[name])
        self.updates = int(state['updates'])


# -- the trainer ------------------------------------------------------------------------------


class _Trainer:
    """State and loop of one training run (one rank)."""

    def __init__(
        self,
        config: ExperimentConfig,
        options: RunOptions,
        distributed: _Distributed,
        stop: threading.Event | None = None,
    ) -> None:
        self.config = config
        self.options = options
        self.dist = distributed
        self.stop = stop
        self.start_time = time.monotonic()
        self.device = resolve_device(options.device, distributed.local_rank)
        self.run_dir = Path(options.run_dir)
        self.last_path = self.run_dir / 'last.pt'
        self.best_path = self.run_dir / 'best.pt'
        train_cfg = config.train
        if train_cfg.batch_size < 1 or train_cfg.epochs < 0 or train_cfg.lr <= 0:
            raise InputError('train.batch_size must be >= 1, train.epochs >= 0 and train.lr > 0')
        if options.init_partial and options.init_from is None:
            raise InputError('--init-partial needs --init-from CKPT')
        if train_cfg.restart_first < 1 or train_cfg.restart_mult < 1:
            raise InputError('train.restart_first and train.restart_mult must be >= 1')
        if (
            train_cfg.early_steps < 0
            or train_cfg.early_num_points < 0
            or (train_cfg.early_steps > 0) != (train_cfg.early_num_points > 0)
        ):
            raise InputError(
                'train.early_steps and train.early_num_points must be both 0 (off) or both > 0'
            )
        if (
            train_cfg.rotation_curriculum_steps < 0
            or train_cfg.cg_first_steps < 0
            or not 0.0 <= train_cfg.rotation_curriculum_start <= 1.0
        ):
            raise InputError(
                'train.rotation_curriculum_steps and train.cg_first_steps must be '
                '>= 0 and train.rotation_curriculum_start in [0, 1]'
            )
        if not 0.0 <= train_cfg.final_decay_fraction < 1.0:
            raise InputError(
                'train.final_decay_fraction must be in [0, 1), got '
                f'{train_cfg.final_decay_fraction}'
            )
        if not 0.0 <= train_cfg.ema_decay < 1.0:
            raise InputError(f'train.ema_decay must be in [0, 1), got {train_cfg.ema_decay}')
        if self.dist.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)

        resume_state = self._read_resume_state()
        _seed_everything(train_cfg.seed)
        self._build_data()

        self.raw_model = ROPNet(config.model)
        self.epoch = 0
        self.step_in_epoch = 0
        self.global_step = 0
        self.steps_this_run = 0
        self.elapsed_s = 0.0
        self.best_error_r = math.inf
        self.last_val: dict[str, float] = {}
        self.epoch_loss = [0.0, 0]
        if resume_state is not None:
            self.raw_model.load_state_dict(resume_state[0])
        elif options.init_from is not None and options.init_partial:
            copied, kept = _copy_matching_weights(self.raw_model, load_model(options.init_from))
            if self.dist.is_main:
                LOG.info(
                    'new run initialised from %s: %d of %d tensors (%d parameters) copied, '
                    '%d keep their initialisation (first: %s)',
                    options.init_from,
                    len(copied),
                    len(copied) + len(kept),
                    sum(self.raw_model.state_dict()[k].numel() for k in copied),
                    len(kept),
                    ', '.join(kept[:3]) or '-',
                )
        elif options.init_from is not None:
            self.raw_model.load_state_dict(
                load_model(options.init_from, config=config.model).state_dict()
            )
            if self.dist.is_main:
                LOG.info('new run initialised from the weights of %s', options.init_from)
        self.raw_model.to(self.device)
        self.ema: _WeightAverage | None = None
        if train_cfg.ema_decay > 0.0:
            self.ema = _WeightAverage(self.raw_model, train_cfg.ema_decay)
            if resume_state is not None and 'ema' in resume_state[1]:
                self.ema.load_state_dict(resume_state[1]['ema'])
        if options.compile:
            compile_model(self.raw_model, self.device)
        self.model: torch.nn.Module = self.raw_model
        if self.dist.enabled:
            # While the CG module trains alone the transformer gets no gradients.
            self.model = DistributedDataParallel(
                self.raw_model,
                device_ids=[self.device.index] if self.device.type == 'cuda' else None,
                find_unused_parameters=train_cfg.cg_first_steps > 0,
            )
        self.loss_fn = ROPNetLoss(config.loss)
        # The fused kernel updates all parameters in one pass (24 ms -> 3 ms per step for the
        # compact network on one CPU core); same algorithm and state, so checkpoints resume
        # either way.
        self.optimizer = torch.optim.Adam(
            self.raw_model.parameters(),
            lr=train_cfg.lr,
            weight_decay=train_cfg.weight_decay,
            fused=self.device.type in ('cpu', 'cuda'),
        )
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
            self.optimizer, T_0=train_cfg.restart_first, T_mult=train_cfg.restart_mult
        )
        if resume_state is not None:
            self._restore(resume_state[1])
        if self.dist.is_main:
            self._write_config()
        self._open_logs(resumed=resume_state is not None)

    # setup

    def _read_resume_state(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]] | None:
        if not self.options.resume:
            if self.last_path.exists():
                raise InputError(
                    f'{self.run_dir} already holds a run ({self.last_path.name}); '
                    'pass --resume to continue it or choose another --run-dir'
                )
            return None
        if not self.last_path.is_file():
            if self.dist.is_main:
                LOG.info('no %s yet: starting a new run', self.last_path)
            return None
        state, model_config, extra = load_checkpoint(self.last_path)
        if extra.get('kind') != STATE_KIND:
            raise CheckpointError(
                f'{self.last_path} holds no training state (it is a '
                'weights-only checkpoint); start a new run in another folder'
            )
        if model_config != self.config.model:
            raise CheckpointError(
                f'{self.last_path} was trained with another model config; resume with the '
                f'same one: {config_to_dict(model_config)} != '
                f'{config_to_dict(self.config.model)}'
            )
        return state, extra

    def _build_data(self) -> None:
        options = self.options
        data_dir = options.data_dir
        if data_dir is None:
            # Rank 0 generates the procedural dataset; the others wait and then read it.
            if self.dist.is_main:
                data_dir = ensure_dataset(progress=self.options.progress)
            if self.dist.enabled:
                dist.barrier()
            if not self.dist.is_main:
                data_dir = ensure_dataset()
        self.data_dir = Path(data_dir)
        if options.train_categories not in ('unseen_train', 'all'):
            raise InputError(
                f'train categories must be unseen_train or all, got {options.train_categories!r}'
            )
        pairs_cfg = self.config.pairs
        train_pairs = (
            pairs_cfg
            if options.num_points is None
            else dataclasses.replace(pairs_cfg, num_points=options.num_points)
        )
        train_shapes = load_split(
            self.data_dir, 'train', categories=options.train_categories, symmetric='TO'
        )
        self.train_set = PairDataset(
            train_shapes, train_pairs, train=True, seed=self.config.train.seed
        )
        # The same pairs at fewer points for the first train.early_steps steps.
        self.early_set = None
        if self.config.train.early_steps > 0:
            self.early_set = PairDataset(
                train_shapes,
                dataclasses.replace(train_pairs, num_points=self.config.train.early_num_points),
                train=True,
                seed=self.config.train.seed,
            )
        if len(self.train_set) == 0:
            raise InputError(f'the training split of {self.data_dir} holds no shapes')
        per_rank = math.ceil(len(self.train_set) / self.dist.world_size)
        self.steps_per_epoch = math.ceil(per_rank / self.config.train.batch_size)

        self.val_set: Dataset[Any] | None = None
        if options.val_pairs > 0:
            val_shapes = load_split(
                self.data_dir, 'test', categories='unseen_test', symmetric='TO'
            )
            val_pairs = PairDataset(
                val_shapes,
                dataclasses.replace(pairs_cfg, noise=True),
                train=False,
                seed=VALIDATION_SEED,
            )
            count = min(options.val_pairs, len(val_pairs))
            if count == 0:
                raise InputError(
                    f'the test split of {self.data_dir} holds no unseen-category '
                    'shapes to validate on; pass --val-pairs 0 to train without'
                )
            self.val_set = Subset(val_pairs, range(self.dist.rank, count, self.dist.world_size))

    def _restore(self, extra: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(extra['optimizer'])
        self.scheduler.load_state_dict(extra['scheduler'])
        self.epoch = int(extra['epoch'])
        self.step_in_epoch = int(extra['step_in_epoch'])
        self.global_step = int(extra['global_step'])
        self.best_error_r = float(extra['best_error_r'])
        self.last_val = dict(extra.get('val') or {})
        self.epoch_loss = [
            float(extra.get('epoch_loss_sum', 0.0)),
            int(extra.get('epoch_loss_count', 0)),
        ]
        same_layout = (
            int(extra['batch_size']) == self.config.train.batch_size
            and int(extra['world_size']) == self.dist.world_size
        )
        if self.step_in_epoch and not same_layout:
            LOG.warning(
                'batch size or world size changed since the checkpoint: epoch %d restarts '
                'from its first batch',
                self.epoch,
            )
            self.step_in_epoch = 0
        rng = extra['rng']
        _set_rng_state(rng[self.dist.rank] if len(rng) == self.dist.world_size else rng[0])
        stored = extra.get('config', {})
        changed = sorted(
            f'{section}.{key}'
            for section, values in config_to_dict(self.config).items()
            for key, value in values.items()
            if stored.get(section, {}).get(key, value) != value
        )
        if self.dist.is_main:
            LOG.info(
                'resumed %s at epoch %d, step %d (global step %d)%s',
                self.last_path,
                self.epoch,
                self.step_in_epoch,
                self.global_step,
                f'; changed settings: {", ".join(changed)}' if changed else '',
            )

    def _write_config(self) -> None:
        record = config_to_dict(self.config)
        record['run'] = {
            'data_dir': str(self.data_dir),
            'train_categories': self.options.train_categories,
            'train_num_points': self.options.num_points or self.config.pairs.num_points,
            'val_pairs': self.options.val_pairs,
            'val_seed': VALIDATION_SEED,
            'device': str(self.device),
            'world_size': self.dist.world_size,
            'workers': self.options.workers,
            'torch': str(torch.__version__),
        }
        _write_text_atomic(self.run_dir / 'config.yaml', yaml.safe_dump(record, sort_keys=False))

    def _open_logs(self, resumed: bool) -> None:
        self.train_log: _CsvLog | None = None
        self.val_log: _CsvLog | None = None
        self.tb: Any = None
        if not self.dist.is_main:
            return
        keep = self.global_step if resumed else None
        self.train_log = _CsvLog(self.run_dir / 'train_log.csv', TRAIN_FIELDS, keep)
        self.val_log = _CsvLog(self.run_dir / 'val_log.csv', VAL_FIELDS, keep)
        if self.options.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as err:
                LOG.warning(
                    'TensorBoard logging disabled (%s); pip install tensorboard, or the '
                    "package's [train] extra, to enable it",
                    err,
                )
            else:
                self.tb = SummaryWriter(
                    str(self.run_dir / 'tensorboard'),
                    purge_step=self.global_step + 1 if resumed else None,
                )

    def _close_logs(self) -> None:
        for log in (self.train_log, self.val_log):
            if log is not None:
                log.close()
        if self.tb is not None:
            self.tb.close()

    # loop

    def _current_train_set(self) -> PairDataset:
        """The early (fewer points) pairs during ``train.early_steps``, then the full ones."""
        if self.early_set is not None and self.global_step < self.config.train.early_steps:
            return self.early_set
        return self.train_set

    def _train_loader(self) -> DataLoader[Any]:
        train_set = self._current_train_set()
        base = DistributedSampler(
            train_set,
            num_replicas=self.dist.world_size,
            rank=self.dist.rank,
            shuffle=True,
            seed=self.config.train.seed,
        )
        base.set_epoch(self.epoch)
        sampler = _SkipSampler(base, self.step_in_epoch * self.config.train.batch_size)
        # A generator of our own keeps the worker seeds off the global RNG, so a resumed run
        # draws exactly what an uninterrupted one does.
        generator = torch.Generator().manual_seed(self.config.train.seed * 100003 + self.epoch)
        return DataLoader(
            train_set,
            batch_size=self.config.train.batch_size,
            sampler=sampler,
            num_workers=self.options.workers,
            pin_memory=self.device.type == 'cuda',
            generator=generator,
            worker_init_fn=_background_worker,
        )

    def _stop_reason(self) -> str | None:
        """Why to stop now, or ``None``. The time budget counts only after this invocation's
        first step, so that every session makes progress however little time it was left."""
        if self.epoch >= self.config.train.epochs:
            return 'epochs'
        if self.options.max_steps is not None and self.global_step >= self.options.max_steps:
            return 'max_steps'
        budget = self.options.time_budget_min
        elapsed = time.monotonic() - self.start_time
        spent = budget is not None and self.steps_this_run > 0 and elapsed >= 60.0 * budget
        requested = self.stop is not None and self.stop.is_set()
        if self.dist.enabled:
            # Every rank must stop at the same step (and decay its learning rate alike), so rank
            # 0's clock and stop request decide for all.
            flags = torch.tensor(
                [float(spent), float(requested), elapsed], dtype=torch.float64, device=self.device
            )
            dist.broadcast(flags, src=0)
            spent, requested = bool(flags[0].item()), bool(flags[1].item())
            elapsed = float(flags[2].item())
        self.elapsed_s = elapsed
        if requested:
            return 'interrupted'
        return 'time_budget' if spent else None

    def _run_progress(self) -> float:
        """How much of this run is done, in [0, 1]: of the time budget when there is one (as
        of the last stop check), else of ``max_steps`` or all epochs' steps."""
        budget = self.options.time_budget_min
        if budget is not None:
            return min(1.0, self.elapsed_s / (60.0 * budget)) if budget > 0 else 1.0
        total = self._total_steps()
        return min(1.0, self.global_step / total) if total > 0 else 1.0

    def _total_steps(self) -> int:
        """Optimiser steps of the whole run: all epochs', or ``max_steps`` if fewer."""
        total = self.config.train.epochs * self.steps_per_epoch
        if self.options.max_steps is not None:
            total = min(total, self.options.max_steps)
        return total

    def _set_lr(self) -> float:
        warmup = self.config.train.warmup_steps
        factor = 1.0 if warmup <= 0 else min(1.0, (self.global_step + 1) / warmup)
        factor *= final_decay_factor(self._run_progress(), self.config.train.final_decay_fraction)
        for group, base_lr in zip(self.optimizer.param_groups, self.scheduler.get_last_lr()):
            group['lr'] = base_lr * factor
        return float(self.optimizer.param_groups[0]['lr'])

    def _rotation_scale(self) -> float:
        """The rotation curriculum's angle scale at this step (1 once it is over or off)."""
        steps = self.config.train.rotation_curriculum_steps
        if steps <= 0 or self.global_step >= steps:
            return 1.0
        start = self.config.train.rotation_curriculum_start
        return start + (1.0 - start) * self.global_step / steps

    def _train_epoch(self, bar: tqdm) -> None:
        """Train until the epoch ends, a stop reason arises or the early phase ends (the caller
        then continues the same epoch at the full point count)."""
        train_set = self._current_train_set()
        train_set.set_epoch(self.epoch)
        early = train_set is self.early_set
        self.model.train()
        ready = time.perf_counter()
        loader: Any = self._train_loader()
        if self.options.prefetch:
            loader = prefetch(loader)
        for raw in loader:
            start = time.perf_counter()
            data_time = start - ready
            lr = self._set_lr()
            rot_scale = self._rotation_scale()
            batch = scale_pair_rotations(batch_to_device(raw, self.device), rot_scale)
            cg_only = self.global_step < self.config.train.cg_first_steps
            result = train_step(
                self.model,
                self.loss_fn,
                self.optimizer,
                batch,
                self.device,
                bf16=self.config.train.bf16,
                grad_clip=self.config.train.grad_clip,
                num_iters=0 if cg_only else None,
            )
            self.global_step += 1
            self.step_in_epoch += 1
            self.steps_this_run += 1
            losses = self._mean_over_ranks(result.losses)
            if not result.skipped and self.ema is not None:
                self.ema.update()
            if not result.skipped:
                self.epoch_loss[0] += losses['total']
                self.epoch_loss[1] += 1
            else:
                LOG.warning('step %d: non-finite gradients, update skipped', self.global_step)
            self._log_step(
                losses,
                {'lr': lr, 'points': int(batch['src'].shape[1]), 'rot_scale': rot_scale},
                result,
                time.perf_counter() - start,
                data_time,
                bar,
            )
            if (
                self.options.checkpoint_every > 0
                and self.global_step % self.options.checkpoint_every == 0
            ):
                self._save(best=False)
            if self._stop_reason() is not None:
                return
            if early and self.global_step >= self.config.train.early_steps:
                return
            ready = time.perf_counter()

    def _mean_over_ranks(self, values: dict[str, float]) -> dict[str, float]:
        """Averages of per-rank scalars (the loss of the whole global batch)."""
        if not self.dist.enabled:
            return values
        names = sorted(values)
        packed = torch.tensor([values[n] for n in names], dtype=torch.float64, device=self.device)
        dist.all_reduce(packed)
        return dict(zip(names, (packed / self.dist.world_size).tolist()))

    def _log_step(
        self,
        losses: dict[str, float],
        state: dict[str, float],
        result: StepResult,
        step_time: float,
        data_time: float,
        bar: tqdm,
    ) -> None:
        """One row of train_log.csv (and TensorBoard); ``state`` holds ``lr``, ``points`` and
        ``rot_scale`` of the step."""
        lr = state['lr']
        bar.update(1)
        if not self.dist.is_main:
            return
        mean = self.epoch_loss[0] / max(1, self.epoch_loss[1])
        bar.set_postfix(
            epoch=self.epoch,
            loss=f'{losses["total"]:.4f}',
            mean=f'{mean:.4f}',
            lr=f'{lr:.2e}',
            refresh=False,
        )
        assert self.train_log is not None
        self.train_log.write(
            {
                'global_step': self.global_step,
                'epoch': self.epoch,
                **state,
                **losses,
                'grad_norm': result.grad_norm,
                'skipped': int(result.skipped),
                'step_time_s': step_time,
                'data_time_s': data_time,
                **{f'{name}_s': value for name, value in result.times_s.items()},
            }
        )
        if self.tb is not None:
            for name, value in losses.items():
                self.tb.add_scalar(f'train/loss_{name}', value, self.global_step)
            self.tb.add_scalar('train/lr', lr, self.global_step)
            self.tb.add_scalar('train/grad_norm', result.grad_norm, self.global_step)

    def _validate(self, model: ROPNet) -> dict[str, float]:
        """The paper's metrics of ``model`` on the validation pairs; every rank takes part, all
        get them."""
        assert self.val_set is not None
        loader = DataLoader(
            self.val_set,
            batch_size=self.config.train.batch_size,
            shuffle=False,
            num_workers=self.options.workers,
            generator=torch.Generator().manual_seed(VALIDATION_SEED),
            worker_init_fn=_background_worker,
        )
        local = predict(model, loader, self.device, bf16=self.config.train.bf16)
        self.model.train()
        if self.dist.enabled:
            parts: list[Any] = [None] * self.dist.world_size
            dist.all_gather_object(parts, local)
            local = Predictions.concatenate(parts)
        return summarise_predictions(local)

    def _end_epoch(self) -> None:
        metrics = self._validate(self.raw_model) if self.val_set is not None else {}
        ema_metrics: dict[str, float] = {}
        if self.val_set is not None and self.ema is not None:
            ema_metrics = {
                f'ema_{name}': value for name, value in self._validate(self.ema.model()).items()
            }
        train_loss = self.epoch_loss[0] / max(1, self.epoch_loss[1])
        lr = float(self.optimizer.param_groups[0]['lr'])
        finished = self.epoch
        self.scheduler.step()
        self.epoch += 1
        self.step_in_epoch = 0
        self.epoch_loss = [0.0, 0]
        improved = bool(metrics) and metrics['error_r_mean'] < self.best_error_r
        if improved:
            self.best_error_r = metrics['error_r_mean']
        self.last_val = metrics
        if self.dist.is_main:
            row = {
                'epoch': finished,
                'global_step': self.global_step,
                'train_loss': train_loss,
                'lr': lr,
                **metrics,
                **ema_metrics,
            }
            assert self.val_log is not None
            self.val_log.write(row)
            self.val_log.flush()
            if self.tb is not None:
                self.tb.add_scalar('train/epoch_loss', train_loss, self.global_step)
                for name, value in {**metrics, **ema_metrics}.items():
                    self.tb.add_scalar(f'val/{name}', value, self.global_step)
            if metrics:
                LOG.info(
                    'epoch %d: loss %.4f, val Error(R) %.3f deg (median %.3f), Error(t) '
                    '%.4f, recall@5deg %.3f, overlap precision CG %.3f%s',
                    finished,
                    train_loss,
                    metrics['error_r_mean'],
                    metrics['error_r_median'],
                    metrics['error_t_mean'],
                    metrics['recall_5deg'],
                    metrics['overlap_precision_cg'],
                    ' (best)' if improved else '',
                )
            else:
                LOG.info('epoch %d: loss %.4f', finished, train_loss)
            if ema_metrics:
                LOG.info(
                    'epoch %d: moving average of the weights: val Error(R) %.3f deg '
                    '(median %.3f), Error(t) %.4f, overlap precision CG %.3f',
                    finished,
                    ema_metrics['ema_error_r_mean'],
                    ema_metrics['ema_error_r_median'],
                    ema_metrics['ema_error_t_mean'],
                    ema_metrics['ema_overlap_precision_cg'],
                )
        self._save(best=improved)

    def _save(self, best: bool) -> None:
        """Write ``last.pt`` (and ``best.pt``); collective under DDP (RNG states are gathered)."""
        rng: list[Any] = [_rng_state()]
        if self.dist.enabled:
            rng = [None] * self.dist.world_size
            dist.all_gather_object(rng, _rng_state())
        if not self.dist.is_main:
            return
        extra = {
            'kind': STATE_KIND,
            'config': config_to_dict(self.config),
            'optimizer': _to_cpu(self.optimizer.state_dict()),
            'scheduler': self.scheduler.state_dict(),
            'epoch': self.epoch,
            'step_in_epoch': self.step_in_epoch,
            'global_step': self.global_step,
            'batch_size': self.config.train.batch_size,
            'world_size': self.dist.world_size,
            'best_error_r': self.best_error_r,
            'val': self.last_val,
            'epoch_loss_sum': self.epoch_loss[0],
            'epoch_loss_count': self.epoch_loss[1],
            'rng': rng,
        }
        if self.ema is not None:
            extra['ema'] = self.ema.state_dict()
        save_checkpoint(self.last_path, self.raw_model, extra)
        if best:
            save_checkpoint(self.best_path, self.raw_model, extra)
        if self.ema is not None:
            save_checkpoint(
                self.run_dir / EMA_NAME,
                self.ema.model(),
                {
                    'kind': WEIGHTS_KIND,
                    'config': extra['config'],
                    'epoch': self.epoch,
                    'global_step': self.global_step,
                    'ema_decay': self.ema.decay,
                    'ema_updates': self.ema.updates,
                    'source': str(self.last_path),
                },
            )
        for log in (self.train_log, self.val_log):
            if log is not None:
                log.flush()
        if self.tb is not None:
            self.tb.flush()

    def run(self) -> TrainSummary:
        """Train until the epochs, ``max_steps`` or the time budget are used up."""
        total = self._total_steps()
        show = self.dist.is_main and self.options.progress
        bar_context = logging_redirect_tqdm() if show else contextlib.nullcontext()
        try:
            with (
                bar_context,
                tqdm(
                    total=total,
                    initial=min(self.global_step, total),
                    unit='step',
                    desc='train',
                    disable=not show,
                    dynamic_ncols=True,
                    mininterval=1.0,
                ) as bar,
            ):
                while (reason := self._stop_reason()) is None:
                    self._train_epoch(bar)
                    if self.step_in_epoch >= self.steps_per_epoch:
                        self._end_epoch()
                    else:
                        self._save(best=False)
        finally:
            self._close_logs()
        digests = [weights_digest(self.raw_model)]
        if self.dist.enabled:
            digests = [None] * self.dist.world_size  # type: ignore[list-item]
            dist.all_gather_object(digests, weights_digest(self.raw_model))
        summary = TrainSummary(
            stop_reason=reason,
            global_step=self.global_step,
            epoch=self.epoch,
            best_error_r=self.best_error_r,
            last_val=self.last_val,
            world_size=self.dist.world_size,
            rank_weight_digests=list(digests),
            last_checkpoint=self.last_path,
            best_checkpoint=self.best_path if self.best_path.is_file() else None,
        )
        if self.dist.is_main:
            if len(set(digests)) > 1:
                LOG.error('the ranks ended with different weights: %s', digests)
            record = dataclasses.asdict(summary)
            record.update(
                last_checkpoint=str(summary.last_checkpoint),
                best_checkpoint=str(summary.best_checkpoint or ''),
                best_error_r=(
                    summary.best_error_r if math.isfinite(summary.best_error_r) else None
                ),
                elapsed_s=time.monotonic() - self.start_time,
            )
            _write_text_atomic(self.run_dir / 'summary.json', json.dumps(record, indent=2))
            LOG.info(
                'stopped (%s) at epoch %d, global step %d; best val Error(R) %.3f deg',
                reason,
                self.epoch,
                self.global_step,
                self.best_error_r,
            )
        return summary


def final_decay_factor(progress: float, fraction: float) -> float:
    """Learning-rate factor of the final linear decay (``train.final_decay_fraction``).

    Args:
        progress: fraction of the run done, in [0, 1].
        fraction: the last fraction of the run over which the factor falls from 1 to 0
            (0: no decay, factor 1 throughout).
    """
    if fraction <= 0.0 or progress <= 1.0 - fraction:
        return 1.0
    return max(0.0, (1.0 - progress) / fraction)


def train(
    config: ExperimentConfig, options: RunOptions, stop: threading.Event | None = None
) -> TrainSummary:
    """Train (or resume) a run; under torchrun every rank calls this.

    Args:
        config: the experiment; on resume its model section must equal the checkpoint's.
        options: run options.
        stop: once set (from a signal handler or another thread), the run stops at the end of
            the step in progress with ``last.pt`` written, ``stop_reason`` ``interrupted``; under
            DDP rank 0's event decides for every rank.

    Returns:
        :class:`TrainSummary` (the same on every rank).

    Raises:
        InputError: bad options or config values.
        DatasetError: the dataset is missing or malformed.
        CheckpointError: ``last.pt`` cannot be resumed with this config.
    """
    distributed = _init_distributed(options.device)
    trainer: _Trainer | None = None
    try:
        trainer = _Trainer(config, options, distributed, stop)
        return trainer.run()
    finally:
        if distributed.owns_group:
            # The DistributedDataParallel wrapper must be freed before its process group:
            # one that outlives it is destroyed at interpreter exit, and gloo then aborts the
            # process ("terminate called without an active exception"; 4-5 runs in 40 of a
            # two-rank CPU job, none in 40 with the wrapper freed first).
            trainer = None
            gc.collect()
            dist.destroy_process_group()


def export_weights(
    checkpoint: str | os.PathLike[str], destination: str | os.PathLike[str], half: bool = True
) -> Path:
    """Weights-only copy of a training checkpoint (no optimiser or RNG state), e.g. to package.

    The config, epoch, global step and validation metrics are kept in ``extra``.

    Args:
        checkpoint: a ``last.pt`` or ``best.pt``.
        destination: the file to write (atomically).
        half: store the weights as fp16 (half the size; loaded back as fp32).

    Raises:
        CheckpointError: ``checkpoint`` is missing or unreadable.
    """
    state, model_config, extra = load_checkpoint(checkpoint)
    model = ROPNet(model_config)
    model.load_state_dict(state)
    kept = {
        key: extra[key]
        for key in ('config', 'epoch', 'global_step', 'best_error_r', 'val')
        if key in extra
    }
    kept.update(kind=WEIGHTS_KIND, source=str(checkpoint))
    return save_checkpoint(destination, model, kept, half=half)


def average_weights(
    checkpoints: Sequence[str | os.PathLike[str]],
    destination: str | os.PathLike[str],
    half: bool = True,
) -> Path:
    """Weights-only checkpoint whose weights are the uniform mean of ``checkpoints``' (a soup).

    Meant for runs that share one ancestor (fine-tuning cycles ``--init-from`` the same weights),
    whose averages stay in one basin. Floating-point tensors are averaged in fp32; integer ones,
    if a config has any, are taken from the first checkpoint.

    Args:
        checkpoints: two or more checkpoints of one model config (training or weights-only).
        destination: the file to write (atomically).
        half: store the weights as fp16.

    Raises:
        InputError: fewer than two checkpoints.
        CheckpointError: one is missing, unreadable or not a valid network (see
            :func:`~ropnet_core.checkpoint.load_model`), or their model configs differ.
    """
    if len(checkpoints) < 2:
        raise InputError(f'averaging needs two or more checkpoints, got {len(checkpoints)}')
    models = [load_model(path) for path in checkpoints]
    for path, other in zip(checkpoints[1:], models[1:]):
        if other.config != models[0].config:
            raise CheckpointError(
                f'{path} has another model config than {checkpoints[0]}; '
                'only checkpoints of one architecture can be averaged'
            )
    states = [m.state_dict() for m in models]
    model = models[0]
    model.load_state_dict(
        {
            k: sum(s[k] for s in states) / len(states) if v.is_floating_point() else v
            for k, v in states[0].items()
        }
    )
    extra = {
        'kind': WEIGHTS_KIND,
        'source': ', '.join(str(p) for p in checkpoints),
        'averaged': len(checkpoints),
    }
    return save_checkpoint(destination, model, extra, half=half)


# -- command line -----------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``ropnet-train``."""
    parser = argparse.ArgumentParser(
        prog='ropnet-train',
        description='Train ROPNet (paper defaults). Resumable; data-parallel under torchrun.',
    )
    parser.add_argument(
        '--data',
        type=Path,
        default=None,
        help='dataset root in the ModelNet40 HDF5 layout (default: the procedural '
        'dataset, generated if missing)',
    )
    parser.add_argument(
        '--run-dir',
        type=Path,
        required=True,
        help='folder of checkpoints (last.pt, best.pt) and logs',
    )
    parser.add_argument(
        '--config',
        type=Path,
        default=None,
        help='YAML with model/loss/pairs/train sections overriding the defaults',
    )
    parser.add_argument('--epochs', type=int, default=None, help='train.epochs (paper: 600)')
    parser.add_argument('--batch-size', type=int, default=None, help='train.batch_size (8)')
    parser.add_argument('--lr', type=float, default=None, help='train.lr (1e-4)')
    parser.add_argument('--seed', type=int, default=None, help='train.seed')
    parser.add_argument(
        '--bf16',
        action=argparse.BooleanOptionalAction,
        default=None,
        help='bfloat16 autocast for forward and loss (train.bf16)',
    )
    parser.add_argument('--device', default='auto', help='auto, cpu, cuda or cuda:N')
    cpus = os.cpu_count() or 1
    parser.add_argument(
        '--workers',
        type=int,
        default=0 if cpus <= 2 else min(4, cpus - 1),
        help='DataLoader worker processes per rank (default: 0 on a CPU with '
        'at most 2 cores, where a worker slows the step more than pair '
        'generation costs in-process, else min(4, cores - 1))',
    )
    parser.add_argument(
        '--max-steps', type=int, default=None, help='stop after this many optimiser steps in total'
    )
    parser.add_argument(
        '--time-budget-min',
        type=float,
        default=None,
        help='stop cleanly, checkpoint written, after this many minutes',
    )
    parser.add_argument(
        '--val-pairs', type=int, default=256, help='validation pairs per epoch (0: no validation)'
    )
    parser.add_argument(
        '--checkpoint-every',
        type=int,
        default=200,
        help='write last.pt every N steps (0: only at epoch ends)',
    )
    parser.add_argument(
        '--num-points',
        type=int,
        default=None,
        help='points per training cloud (overrides pairs.num_points for '
        'training only, e.g. fewer points early)',
    )
    parser.add_argument(
        '--train-categories',
        choices=('unseen_train', 'all'),
        default='unseen_train',
        help='train on the categories not held out (paper: the first 20) or on all',
    )
    parser.add_argument(
        '--resume', action='store_true', help='continue from RUN_DIR/last.pt if it exists'
    )
    parser.add_argument(
        '--init-from',
        type=Path,
        default=None,
        metavar='CKPT',
        help='start a new run from these weights (fresh optimiser/schedule)',
    )
    parser.add_argument(
        '--init-partial',
        action='store_true',
        help='with --init-from: copy only the tensors whose name and shape '
        'match (the checkpoint may be of another width)',
    )
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    parser.add_argument('--no-tensorboard', action='store_true', help='no TensorBoard logs')
    parser.add_argument(
        '--compile',
        action=argparse.BooleanOptionalAction,
        default=True,
        help='torch.compile the CG module and the transformer (about 1.4x '
        'faster steps on a CPU after a one-off compilation of about a '
        'minute; skipped with a warning when no C++ compiler is found)',
    )
    parser.add_argument(
        '--prefetch',
        action=argparse.BooleanOptionalAction,
        default=False,
        help='make the next batch in a background thread during the step (the '
        'same batches either way); for CPUs with idle cores: on 2 busy '
        'cores it cost 14 ms more per step than it hid',
    )
    parser.add_argument('--log-level', default='INFO', help='logging level')
    return parser


def _stored_config(run_dir: Path) -> dict[str, Any] | None:
    """The config kept in ``run_dir/last.pt``, or ``None`` without one."""
    path = run_dir / 'last.pt'
    if not path.is_file():
        return None
    _, _, extra = load_checkpoint(path)
    stored = extra.get('config')
    if extra.get('kind') != STATE_KIND or not isinstance(stored, dict):
        raise CheckpointError(f'{path} holds no training state; start a new run elsewhere')
    return stored


def config_from_args(args: argparse.Namespace) -> ExperimentConfig:
    """Defaults (or, with ``--resume``, the checkpoint's config), then YAML, then flags."""
    base = ExperimentConfig()
    if args.resume:
        stored = _stored_config(args.run_dir)
        if stored is not None:
            base = merge_config(base, stored)
    if args.config is not None:
        base = merge_config(base, load_yaml_overrides(args.config))
    flags = {
        'epochs': args.epochs,
        'batch_size': args.batch_size,
        'lr': args.lr,
        'seed': args.seed,
        'bf16': args.bf16,
    }
    return merge_config(base, {'train': {k: v for k, v in flags.items() if v is not None}})


class SignalStop:
    """Turns the first SIGINT or SIGTERM into a stop request for :func:`train`.

    ``event`` is set by the first signal (training then stops after the step in progress,
    checkpoint written); a second one raises :class:`KeyboardInterrupt` at once. Handlers are
    installed only in the main thread, a signal the process was started ignoring stays ignored
    (SIGINT of a job a non-interactive shell put in the background), and the previous handlers
    come back on exit.

    Attributes:
        event: the stop request to pass to :func:`train`.
        signum: the first signal received, or ``None``.
    """

    def __init__(
        self, signals: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)
    ) -> None:
        self.signals = signals
        self.event = threading.Event()
        self.signum: int | None = None
        self._previous: dict[signal.Signals, Any] = {}

    def _handle(self, signum: int, frame: object) -> None:
        if self.event.is_set():
            raise KeyboardInterrupt
        self.signum = signum
        self.event.set()
        LOG.warning(
            '%s: stopping after the step in progress and writing last.pt (--resume '
            'continues); send it again to abort at once',
            signal.Signals(signum).name,
        )

    def __enter__(self) -> Self:
        if threading.current_thread() is threading.main_thread():
            for sig in self.signals:
                if signal.getsignal(sig) is not signal.SIG_IGN:
                    self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ropnet-train``; returns the exit status (128 + the signal's number
    after a stop by Ctrl-C or SIGTERM, as a shell reports a job the signal ended)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format='%(asctime)s %(levelname)s %(name)s: %(message)s'
    )
    for name, value in (
        ('--workers', args.workers),
        ('--val-pairs', args.val_pairs),
        ('--checkpoint-every', args.checkpoint_every),
    ):
        if value < 0:
            parser.error(f'{name} must be >= 0')
    if args.num_points is not None and args.num_points < 1:
        parser.error('--num-points must be >= 1')
    try:
        config = config_from_args(args)
        options = RunOptions(
            run_dir=args.run_dir,
            data_dir=args.data,
            device=args.device,
            workers=args.workers,
            max_steps=args.max_steps,
            time_budget_min=args.time_budget_min,
            val_pairs=args.val_pairs,
            resume=args.resume,
            init_from=args.init_from,
            init_partial=args.init_partial,
            checkpoint_every=args.checkpoint_every,
            num_points=args.num_points,
            train_categories=args.train_categories,
            progress=not args.no_progress,
            tensorboard=not args.no_tensorboard,
            compile=args.compile,
            prefetch=args.prefetch,
        )
        with SignalStop() as stopper:
            summary = train(config, options, stopper.event)
    except RopnetError as err:
        print(f'ropnet-train: error: {err}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f'ropnet-train: aborted; {args.run_dir / "last.pt"} holds the last checkpoint written',
            file=sys.stderr,
        )
        return 128 + signal.SIGINT
    if len(set(summary.rank_weight_digests)) != 1:
        return 1
    if summary.stop_reason == 'interrupted' and stopper.signum is not None:
        return 128 + stopper.signum
    return 0


if __name__ == '__main__':
    sys.exit(main())
