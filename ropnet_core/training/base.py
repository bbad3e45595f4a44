"""The set-up of a training run: resume or a new start, the model on its device, the moving
average, DDP, the optimiser and schedule, the checkpoints and the run's records.

:class:`BaseTrainer` knows nothing of the network, its data or its metrics; an experiment
provides them by overriding its hooks (:class:`ropnet_core.training.ropnet.ROPNetTrainer`).
"""

from __future__ import annotations

import abc
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import yaml
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset

from ropnet_core.checkpoint import save_checkpoint
from ropnet_core.config import config_to_dict
from ropnet_core.device import resolve_device
from ropnet_core.errors import InputError
from ropnet_core.training.distributed import Distributed
from ropnet_core.training.ema import WeightAverage
from ropnet_core.training.loaders import eval_loader, train_loader
from ropnet_core.training.logs import RunLogs, TrainSummary, write_summary, write_text_atomic
from ropnet_core.training.options import ExperimentConfig, RunOptions
from ropnet_core.training.schedule import LearningRateSchedule, check_schedule
from ropnet_core.training.state import (
    STATE_KIND,
    Progress,
    changed_settings,
    read_resume_state,
    rng_state,
    seed_everything,
    set_rng_state,
    to_cpu,
)
from ropnet_core.training.step import StepResult
from ropnet_core.training.weights import WEIGHTS_KIND, weights_digest

__all__ = ['EMA_NAME', 'BaseTrainer', 'StepCallback']

LOG = logging.getLogger(__name__)

EMA_NAME = 'last_ema.pt'
"""Weights-only checkpoint of the moving average, written beside ``last.pt``."""

StepCallback = Callable[[int, StepResult], None]
"""Called on every rank after each optimiser step with the global step and its result."""


class BaseTrainer(abc.ABC):
    """Set-up, resume, checkpoints and summary of one training run (one rank); the loop is
    :class:`~ropnet_core.training.trainer.Trainer`'s.

    A subclass provides the experiment through these methods: :meth:`build_data`,
    :meth:`build_model`, :meth:`epoch_dataset`, :meth:`train_batch`, :meth:`validate` (when
    :attr:`has_validation`), :meth:`run_record` and :meth:`report_epoch`, and the log columns
    :attr:`train_fields` and :attr:`val_fields`. The validation metric
    :attr:`best_metric` (lower is better) selects ``best.pt``.

    Args:
        config: the experiment; on resume its model section must equal the checkpoint's.
        options: run options.
        distributed: this process's rank in the job.
        stop: once set, the run stops at the end of the step in progress with ``last.pt``
            written; under DDP rank 0's event decides for every rank.
        on_step: called after each optimiser step (:data:`StepCallback`).
    """

    train_fields: tuple[str, ...] = ()
    val_fields: tuple[str, ...] = ()
    best_metric = 'error_r_mean'

    def __init__(
        self,
        config: ExperimentConfig,
        options: RunOptions,
        distributed: Distributed,
        stop: threading.Event | None = None,
        on_step: StepCallback | None = None,
    ) -> None:
        self.config = config
        self.options = options
        self.dist = distributed
        self.stop = stop
        self.on_step = on_step
        self.start_time = time.monotonic()
        self.device = resolve_device(options.device, distributed.local_rank)
        self.run_dir = Path(options.run_dir)
        self.last_path = self.run_dir / 'last.pt'
        self.best_path = self.run_dir / 'best.pt'
        self.check_config()
        if self.dist.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        resume_state = read_resume_state(
            self.last_path, options.resume, config.model, log=self.dist.is_main
        )
        seed_everything(config.train.seed)
        self.build_data()
        self.progress = Progress()
        self.raw_model = self.build_model(None if resume_state is None else resume_state[0])
        self.raw_model.to(self.device)
        self._build_optimisation(None if resume_state is None else resume_state[1])
        if self.dist.is_main:
            self._write_config()
        self.logs: RunLogs | None = None
        if self.dist.is_main:
            self.logs = RunLogs(
                self.run_dir,
                self.train_fields,
                self.val_fields,
                self.progress.global_step if resume_state is not None else None,
                self.options.tensorboard,
            )

    # what an experiment provides

    def check_config(self) -> None:
        """Refuse config values the loop cannot follow (extend it for the experiment's own).

        Raises:
            InputError: see :func:`~ropnet_core.training.schedule.check_schedule`; or
                ``train.ema_decay`` outside [0, 1).
        """
        check_schedule(self.config.train)
        if not 0.0 <= self.config.train.ema_decay < 1.0:
            raise InputError(
                f'train.ema_decay must be in [0, 1), got {self.config.train.ema_decay}'
            )

    @abc.abstractmethod
    def build_data(self) -> None:
        """Make the data sets; must set :attr:`steps_per_epoch` (steps per epoch per rank)."""

    @abc.abstractmethod
    def build_model(self, state: dict[str, torch.Tensor] | None) -> nn.Module:
        """The network to train, holding ``state`` when resuming; the loss if it has one."""

    def prepare_model(self) -> None:
        """Called on the model on its device, before DDP wraps it (e.g. to compile it)."""

    @property
    def has_unused_parameters(self) -> bool:
        """Whether some steps leave parameters without gradients (DDP must then look)."""
        return False

    @property
    def has_validation(self) -> bool:
        return False

    @abc.abstractmethod
    def epoch_dataset(self) -> tuple[Dataset[Any], int | None]:
        """The data set of the epoch in progress and the global step at which the loop must
        leave it early (a phase that ends mid-epoch), or ``None``."""

    @abc.abstractmethod
    def train_batch(self, raw: Any) -> tuple[StepResult, dict[str, float]]:
        """One optimiser step on a batch of the loader; returns the step's result and extra
        ``train_log.csv`` values."""

    @abc.abstractmethod
    def validate(self, model: nn.Module) -> dict[str, float]:
        """Validation metrics of ``model`` (every rank takes part, all get them)."""

    def run_record(self) -> dict[str, Any]:
        """The ``run`` section of ``config.yaml``."""
        return {'device': str(self.device), 'world_size': self.dist.world_size}

    def report_epoch(
        self,
        epoch: int,
        train_loss: float,
        metrics: dict[str, float],
        ema_metrics: dict[str, float],
        improved: bool,
    ) -> None:
        """Log an epoch's end (rank 0)."""
        LOG.info('epoch %d: loss %.4f', epoch, train_loss)

    # set-up

    def _build_optimisation(self, resume_extra: dict[str, Any] | None) -> None:
        """Moving average, compilation, DDP, optimiser and schedule; restored on resume."""
        train_cfg = self.config.train
        self.ema: WeightAverage | None = None
        if train_cfg.ema_decay > 0.0:
            self.ema = WeightAverage(self.raw_model, train_cfg.ema_decay)
            if resume_extra is not None and 'ema' in resume_extra:
                self.ema.load_state_dict(resume_extra['ema'])
        self.prepare_model()
        self.model: nn.Module = self.raw_model
        if self.dist.enabled:
            self.model = DistributedDataParallel(
                self.raw_model,
                device_ids=[self.device.index] if self.device.type == 'cuda' else None,
                find_unused_parameters=self.has_unused_parameters,
            )
        # The fused kernel updates all parameters in one pass (24 ms -> 3 ms per step for the
        # compact network on one CPU core); same algorithm and state, so checkpoints resume
        # either way.
        self.optimizer = torch.optim.Adam(
            self.raw_model.parameters(),
            lr=train_cfg.lr,
            weight_decay=train_cfg.weight_decay,
            fused=self.device.type in ('cpu', 'cuda'),
        )
        self.schedule = LearningRateSchedule(self.optimizer, train_cfg)
        if resume_extra is not None:
            self._restore(resume_extra)

    def _restore(self, extra: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(extra['optimizer'])
        self.schedule.load_state_dict(extra['scheduler'])
        progress = self.progress
        progress.restore(extra)
        same_layout = (
            int(extra['batch_size']) == self.config.train.batch_size
            and int(extra['world_size']) == self.dist.world_size
        )
        if progress.step_in_epoch and not same_layout:
            LOG.warning(
                'batch size or world size changed since the checkpoint: epoch %d restarts '
                'from its first batch',
                progress.epoch,
            )
            progress.step_in_epoch = 0
        rng = extra['rng']
        set_rng_state(rng[self.dist.rank] if len(rng) == self.dist.world_size else rng[0])
        changed = changed_settings(config_to_dict(self.config), extra.get('config', {}))
        if self.dist.is_main:
            LOG.info(
                'resumed %s at epoch %d, step %d (global step %d)%s',
                self.last_path,
                progress.epoch,
                progress.step_in_epoch,
                progress.global_step,
                f'; changed settings: {", ".join(changed)}' if changed else '',
            )

    def _write_config(self) -> None:
        record = config_to_dict(self.config)
        record['run'] = self.run_record()
        write_text_atomic(self.run_dir / 'config.yaml', yaml.safe_dump(record, sort_keys=False))

    # data

    def train_loader(self, dataset: Dataset[Any]) -> DataLoader[Any]:
        """The rest of the epoch in progress of ``dataset`` (this rank's share)."""
        return train_loader(
            dataset,
            self.dist,
            seed=self.config.train.seed,
            epoch=self.progress.epoch,
            skip_batches=self.progress.step_in_epoch,
            batch_size=self.config.train.batch_size,
            workers=self.options.workers,
            pin_memory=self.device.type == 'cuda',
        )

    def eval_loader(self, dataset: Dataset[Any], seed: int) -> DataLoader[Any]:
        """``dataset`` in order, in training-size batches."""
        return eval_loader(
            dataset,
            seed=seed,
            batch_size=self.config.train.batch_size,
            workers=self.options.workers,
        )

    def _save(self, best: bool) -> None:
        """Write ``last.pt`` (and ``best.pt``); collective under DDP (RNG states are gathered)."""
        rng = self.dist.gather(rng_state())
        if not self.dist.is_main:
            return
        extra = {
            'kind': STATE_KIND,
            'config': config_to_dict(self.config),
            'optimizer': to_cpu(self.optimizer.state_dict()),
            'scheduler': self.schedule.state_dict(),
            **self.progress.to_extra(),
            'batch_size': self.config.train.batch_size,
            'world_size': self.dist.world_size,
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
                    'epoch': self.progress.epoch,
                    'global_step': self.progress.global_step,
                    'ema_decay': self.ema.decay,
                    'ema_updates': self.ema.updates,
                    'source': str(self.last_path),
                },
            )
        if self.logs is not None:
            self.logs.flush()

    def _summarise(self, reason: str) -> TrainSummary:
        """The summary of the stopped run (``summary.json`` on rank 0)."""
        digests = self.dist.gather(weights_digest(self.raw_model))
        progress = self.progress
        summary = TrainSummary(
            stop_reason=reason,
            global_step=progress.global_step,
            epoch=progress.epoch,
            best_error_r=progress.best_error_r,
            last_val=progress.last_val,
            world_size=self.dist.world_size,
            rank_weight_digests=list(digests),
            last_checkpoint=self.last_path,
            best_checkpoint=self.best_path if self.best_path.is_file() else None,
        )
        if not self.dist.is_main:
            return summary
        if len(set(digests)) > 1:
            LOG.error('the ranks ended with different weights: %s', digests)
        write_summary(self.run_dir / 'summary.json', summary, time.monotonic() - self.start_time)
        LOG.info(
            'stopped (%s) at epoch %d, global step %d; best val Error(R) %.3f deg',
            *(reason, progress.epoch, progress.global_step, progress.best_error_r),
        )
        return summary
