"""The generic training loop: epochs of optimiser steps with the learning-rate schedule, the
moving average, logs, periodic checkpoints, validation at epoch ends, and stops at the end of
the epochs, at ``max_steps``, when the time budget is spent or on request.

:class:`Trainer` knows nothing of the network, its data or its metrics; an experiment
subclasses it and provides them (:class:`ropnet_core.training.ropnet.ROPNetTrainer`).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterable
from typing import Any

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from ropnet_core.training.base import BaseTrainer, StepCallback
from ropnet_core.training.logs import TrainSummary
from ropnet_core.training.schedule import run_progress
from ropnet_core.training.step import StepResult, prefetch

__all__ = ['StepCallback', 'TrainSummary', 'Trainer']

LOG = logging.getLogger(__name__)


class Trainer(BaseTrainer):
    """The loop of one training run (one rank); see :class:`BaseTrainer` for the experiment's
    hooks and the arguments."""

    # loop

    def _stop_reason(self) -> str | None:
        """Why to stop now, or ``None``. The time budget counts only after this invocation's
        first step, so that every invocation makes progress however little time it was left."""
        if self.progress.epoch >= self.config.train.epochs:
            return 'epochs'
        if (
            self.options.max_steps is not None
            and self.progress.global_step >= self.options.max_steps
        ):
            return 'max_steps'
        budget = self.options.time_budget_min
        elapsed = time.monotonic() - self.start_time
        spent = (
            budget is not None and self.progress.steps_this_run > 0 and elapsed >= 60.0 * budget
        )
        requested = self.stop is not None and self.stop.is_set()
        # Every rank must stop at the same step (and decay its learning rate alike), so rank 0's
        # clock and stop request decide for all.
        flags = self.dist.from_main([float(spent), float(requested), elapsed], self.device)
        spent, requested, elapsed = bool(flags[0]), bool(flags[1]), float(flags[2])
        self.progress.elapsed_s = elapsed
        if requested:
            return 'interrupted'
        return 'time_budget' if spent else None

    def total_steps(self) -> int:
        """Optimiser steps of the whole run: all epochs', or ``max_steps`` if fewer."""
        total = self.config.train.epochs * self.steps_per_epoch
        if self.options.max_steps is not None:
            total = min(total, self.options.max_steps)
        return total

    def _train_epoch(self, bar: tqdm) -> None:
        """Train until the epoch ends, a stop reason arises or the data set's phase ends (the
        caller then continues the same epoch with the next one)."""
        dataset, phase_end = self.epoch_dataset()
        self.model.train()
        ready = time.perf_counter()
        batches: Iterable[Any] = self.train_loader(dataset)
        if self.options.prefetch:
            batches = prefetch(batches)
        for raw in batches:
            start = time.perf_counter()
            progress = run_progress(
                self.progress.elapsed_s,
                self.options.time_budget_min,
                self.progress.global_step,
                self.total_steps(),
            )
            lr = self.schedule.apply(self.progress.global_step, progress)
            result, logged = self.train_batch(raw)
            self._after_step(result, {'lr': lr, **logged}, start, start - ready, bar)
            if self._stop_reason() is not None:
                return
            if phase_end is not None and self.progress.global_step >= phase_end:
                return
            ready = time.perf_counter()

    def _after_step(
        self,
        result: StepResult,
        logged: dict[str, float],
        start: float,
        data_time: float,
        bar: tqdm,
    ) -> None:
        progress = self.progress
        progress.global_step += 1
        progress.step_in_epoch += 1
        progress.steps_this_run += 1
        losses = self.dist.mean(result.losses, self.device)
        if not result.skipped and self.ema is not None:
            self.ema.update()
        if not result.skipped:
            progress.epoch_loss_sum += losses['total']
            progress.epoch_loss_count += 1
        else:
            LOG.warning('step %d: non-finite gradients, update skipped', progress.global_step)
        self._log_step(losses, logged, result, time.perf_counter() - start, data_time, bar)
        every = self.options.checkpoint_every
        if every > 0 and progress.global_step % every == 0:
            self._save(best=False)
        if self.on_step is not None:
            self.on_step(progress.global_step, result)

    def _log_step(
        self,
        losses: dict[str, float],
        logged: dict[str, float],
        result: StepResult,
        step_time: float,
        data_time: float,
        bar: tqdm,
    ) -> None:
        """One row of train_log.csv (and TensorBoard); ``logged`` holds ``lr`` and the
        experiment's values of the step."""
        lr = logged['lr']
        bar.update(1)
        if self.logs is None:
            return
        step = self.progress.global_step
        bar.set_postfix(
            epoch=self.progress.epoch,
            loss=f'{losses["total"]:.4f}',
            mean=f'{self.progress.epoch_loss:.4f}',
            lr=f'{lr:.2e}',
            refresh=False,
        )
        self.logs.train.write(
            {
                'global_step': step,
                'epoch': self.progress.epoch,
                **logged,
                **losses,
                'grad_norm': result.grad_norm,
                'skipped': int(result.skipped),
                'step_time_s': step_time,
                'data_time_s': data_time,
                **{f'{name}_s': value for name, value in result.times_s.items()},
            }
        )
        self.logs.scalars('train/loss_', losses, step)
        self.logs.scalars('train/', {'lr': lr, 'grad_norm': result.grad_norm}, step)

    def _validate_all(self) -> tuple[dict[str, float], dict[str, float]]:
        """Validation metrics of the weights and (``ema_*``) of their moving average."""
        if not self.has_validation:
            return {}, {}
        metrics = self.validate(self.raw_model)
        if self.ema is None:
            return metrics, {}
        return metrics, {f'ema_{k}': v for k, v in self.validate(self.ema.model()).items()}

    def _end_epoch(self) -> None:
        metrics, ema_metrics = self._validate_all()
        progress = self.progress
        train_loss = progress.epoch_loss
        lr = float(self.optimizer.param_groups[0]['lr'])
        finished = progress.epoch
        self.schedule.end_epoch()
        progress.epoch += 1
        progress.step_in_epoch = 0
        progress.epoch_loss_sum, progress.epoch_loss_count = 0.0, 0
        improved = bool(metrics) and metrics[self.best_metric] < progress.best_error_r
        if improved:
            progress.best_error_r = metrics[self.best_metric]
        progress.last_val = metrics
        if self.logs is not None:
            row = {
                'epoch': finished,
                'global_step': progress.global_step,
                'train_loss': train_loss,
                'lr': lr,
                **metrics,
                **ema_metrics,
            }
            self.logs.val.write(row)
            self.logs.val.flush()
            self.logs.scalars('train/', {'epoch_loss': train_loss}, progress.global_step)
            self.logs.scalars('val/', {**metrics, **ema_metrics}, progress.global_step)
            self.report_epoch(finished, train_loss, metrics, ema_metrics, improved)
        self._save(best=improved)

    def run(self) -> TrainSummary:
        """Train until the epochs, ``max_steps`` or the time budget are used up."""
        total = self.total_steps()
        show = self.dist.is_main and self.options.progress
        bar_context = logging_redirect_tqdm() if show else contextlib.nullcontext()
        try:
            with (
                bar_context,
                tqdm(
                    total=total,
                    initial=min(self.progress.global_step, total),
                    unit='step',
                    desc='train',
                    disable=not show,
                    dynamic_ncols=True,
                    mininterval=1.0,
                ) as bar,
            ):
                while (reason := self._stop_reason()) is None:
                    self._train_epoch(bar)
                    if self.progress.step_in_epoch >= self.steps_per_epoch:
                        self._end_epoch()
                    else:
                        self._save(best=False)
        finally:
            if self.logs is not None:
                self.logs.close()
        return self._summarise(reason)
