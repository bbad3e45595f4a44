"""Training state that survives a restart: the counters, RNG states and the resume checkpoint.

``last.pt`` is a :func:`~ropnet_core.checkpoint.save_checkpoint` file whose ``extra`` holds
``kind`` (:data:`STATE_KIND`), ``config``, ``optimizer``, ``scheduler``, the counters of
:class:`Progress`, ``batch_size``, ``world_size``, ``rng`` (one entry per rank) and, with a
moving average of the weights, ``ema``. Everything in it is plain data (tensors, numbers,
strings, lists, dicts), so that it loads with ``weights_only=True``.
"""

from __future__ import annotations

import logging
import math
import random
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ropnet_core.checkpoint import load_checkpoint
from ropnet_core.config import ModelConfig, config_to_dict
from ropnet_core.errors import CheckpointError, InputError

__all__ = [
    'STATE_KIND',
    'Progress',
    'changed_settings',
    'read_resume_state',
    'rng_state',
    'seed_everything',
    'set_rng_state',
    'stored_config',
    'to_cpu',
]

LOG = logging.getLogger(__name__)

STATE_KIND = 'ropnet-train-state'
"""``extra['kind']`` of a full training-state checkpoint (``last.pt``, ``best.pt``)."""


@dataclass
class Progress:
    """Where a run is; every field but ``steps_this_run`` and ``elapsed_s`` is checkpointed.

    Attributes:
        epoch: completed epochs.
        step_in_epoch: optimiser steps taken in the current epoch.
        global_step: optimiser steps taken in total.
        steps_this_run: optimiser steps taken by this invocation.
        elapsed_s: this invocation's wall time at the last stop check (rank 0's clock).
        best_error_r: lowest validation mean Error(R) so far (deg; ``inf`` without one).
        last_val: metrics of the last validation (empty if none ran).
        epoch_loss_sum: sum of this epoch's step losses (steps not skipped).
        epoch_loss_count: number of those steps.
    """

    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0
    steps_this_run: int = 0
    elapsed_s: float = 0.0
    best_error_r: float = math.inf
    last_val: dict[str, float] = field(default_factory=dict)
    epoch_loss_sum: float = 0.0
    epoch_loss_count: int = 0

    @property
    def epoch_loss(self) -> float:
        """Mean step loss of the epoch so far (0 before its first step)."""
        return self.epoch_loss_sum / max(1, self.epoch_loss_count)

    def to_extra(self) -> dict[str, Any]:
        """The checkpointed counters, under their keys in ``extra``."""
        return {
            'epoch': self.epoch,
            'step_in_epoch': self.step_in_epoch,
            'global_step': self.global_step,
            'best_error_r': self.best_error_r,
            'val': self.last_val,
            'epoch_loss_sum': self.epoch_loss_sum,
            'epoch_loss_count': self.epoch_loss_count,
        }

    def restore(self, extra: Mapping[str, Any]) -> None:
        """Set the checkpointed counters from a checkpoint's ``extra``."""
        self.epoch = int(extra['epoch'])
        self.step_in_epoch = int(extra['step_in_epoch'])
        self.global_step = int(extra['global_step'])
        self.best_error_r = float(extra['best_error_r'])
        self.last_val = dict(extra.get('val') or {})
        self.epoch_loss_sum = float(extra.get('epoch_loss_sum', 0.0))
        self.epoch_loss_count = int(extra.get('epoch_loss_count', 0))


def to_cpu(value: Any) -> Any:
    """``value`` with every tensor in it (nested dicts, lists, tuples) detached onto the CPU."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: to_cpu(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_cpu(v) for v in value)
    return value


def rng_state() -> dict[str, Any]:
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


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore what :func:`rng_state` returned (CUDA states only on as many devices)."""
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


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global RNGs."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def read_resume_state(
    last_path: Path, resume: bool, model_config: ModelConfig, log: bool = True
) -> tuple[dict[str, torch.Tensor], dict[str, Any]] | None:
    """The weights and ``extra`` of ``last_path`` to resume from, or ``None`` for a new run.

    Args:
        last_path: the run's ``last.pt``.
        resume: continue the run in ``last_path``'s folder when there is one.
        model_config: the model config of this invocation (must equal the checkpoint's).
        log: log that a new run starts (rank 0).

    Raises:
        InputError: not resuming, but ``last_path`` exists (a new run never overwrites one).
        CheckpointError: ``last_path`` holds no training state or another model config.
    """
    if not resume:
        if last_path.exists():
            raise InputError(
                f'{last_path.parent} already holds a run ({last_path.name}); '
                'pass --resume to continue it or choose another --run-dir'
            )
        return None
    if not last_path.is_file():
        if log:
            LOG.info('no %s yet: starting a new run', last_path)
        return None
    state, stored_model, extra = load_checkpoint(last_path)
    if extra.get('kind') != STATE_KIND:
        raise CheckpointError(
            f'{last_path} holds no training state (it is a '
            'weights-only checkpoint); start a new run in another folder'
        )
    if stored_model != model_config:
        raise CheckpointError(
            f'{last_path} was trained with another model config; resume with the '
            f'same one: {config_to_dict(stored_model)} != '
            f'{config_to_dict(model_config)}'
        )
    return state, extra


def stored_config(run_dir: Path) -> dict[str, Any] | None:
    """The config kept in ``run_dir/last.pt``, or ``None`` without one.

    Raises:
        CheckpointError: ``last.pt`` is unreadable or holds no training state.
    """
    path = run_dir / 'last.pt'
    if not path.is_file():
        return None
    _, _, extra = load_checkpoint(path)
    stored = extra.get('config')
    if extra.get('kind') != STATE_KIND or not isinstance(stored, dict):
        raise CheckpointError(f'{path} holds no training state; start a new run elsewhere')
    return stored


def changed_settings(config: Mapping[str, Any], stored: Mapping[str, Any]) -> list[str]:
    """``section.key`` of every setting of ``config`` whose value differs from ``stored``'s
    (both nested dicts of :func:`~ropnet_core.config.config_to_dict`), sorted."""
    return sorted(
        f'{section}.{key}'
        for section, values in config.items()
        for key, value in values.items()
        if stored.get(section, {}).get(key, value) != value
    )
