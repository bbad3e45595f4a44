"""The learning-rate schedule: cosine annealing with warm restarts stepped once per epoch, times
a linear warm-up over the first optimiser steps and a final linear decay over the last part of
the run (``train.warmup_steps``, ``train.final_decay_fraction``)."""

from __future__ import annotations

from typing import Any

import torch

from ropnet_core.config import TrainConfig
from ropnet_core.errors import InputError

__all__ = [
    'LearningRateSchedule',
    'check_schedule',
    'final_decay_factor',
    'run_progress',
    'warmup_factor',
]


def check_schedule(config: TrainConfig) -> None:
    """Refuse values the schedule cannot follow.

    Raises:
        InputError: ``batch_size`` < 1, ``epochs`` < 0, ``lr`` <= 0, a restart period or
            factor < 1, or ``final_decay_fraction`` outside [0, 1).
    """
    if config.batch_size < 1 or config.epochs < 0 or config.lr <= 0:
        raise InputError('train.batch_size must be >= 1, train.epochs >= 0 and train.lr > 0')
    if config.restart_first < 1 or config.restart_mult < 1:
        raise InputError('train.restart_first and train.restart_mult must be >= 1')
    if not 0.0 <= config.final_decay_fraction < 1.0:
        raise InputError(
            f'train.final_decay_fraction must be in [0, 1), got {config.final_decay_fraction}'
        )


def warmup_factor(global_step: int, warmup_steps: int) -> float:
    """Learning-rate factor of the linear warm-up for the step after ``global_step`` steps."""
    return 1.0 if warmup_steps <= 0 else min(1.0, (global_step + 1) / warmup_steps)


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


def run_progress(
    elapsed_s: float, budget_min: float | None, global_step: int, total_steps: int
) -> float:
    """How much of a run is done, in [0, 1]: of the time budget when there is one, else of the
    run's optimiser steps.

    Args:
        elapsed_s: wall time of this invocation so far (s).
        budget_min: its time budget (min), or ``None``.
        global_step: optimiser steps taken in total.
        total_steps: optimiser steps of the whole run.
    """
    if budget_min is not None:
        return min(1.0, elapsed_s / (60.0 * budget_min)) if budget_min > 0 else 1.0
    return min(1.0, global_step / total_steps) if total_steps > 0 else 1.0


class LearningRateSchedule:
    """Sets an optimiser's learning rate before every step and anneals it at every epoch end.

    The cosine part is :class:`torch.optim.lr_scheduler.CosineAnnealingWarmRestarts`; its state
    dict is the checkpoint's ``scheduler`` entry.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, config: TrainConfig) -> None:
        self.optimizer = optimizer
        self.warmup_steps = config.warmup_steps
        self.final_decay_fraction = config.final_decay_fraction
        self.cosine = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
            optimizer, T_0=config.restart_first, T_mult=config.restart_mult
        )

    def apply(self, global_step: int, progress: float) -> float:
        """Set the rate of the next step; returns that of the first parameter group.

        Args:
            global_step: optimiser steps taken so far.
            progress: fraction of the run done (:func:`run_progress`).
        """
        factor = warmup_factor(global_step, self.warmup_steps)
        factor *= final_decay_factor(progress, self.final_decay_fraction)
        for group, base_lr in zip(self.optimizer.param_groups, self.cosine.get_last_lr()):
            group['lr'] = base_lr * factor
        return float(self.optimizer.param_groups[0]['lr'])

    def end_epoch(self) -> None:
        """Advance the cosine annealing by one epoch."""
        self.cosine.step()

    def state_dict(self) -> dict[str, Any]:
        return self.cosine.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.cosine.load_state_dict(state)
