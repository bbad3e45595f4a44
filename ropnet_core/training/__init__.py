"""Training ROPNet (``ropnet-train``): resumable, on CPU, GPU or torchrun.

The recipe defaults are App. B's: Adam with learning rate 1e-4, batch 8, one TFMR iteration in
training, cosine annealing with warm restarts (first restart after 40, factor 2) over 600
epochs. The paper calls the restart period "iterations"; here they are epochs and the scheduler
steps once per epoch, which makes the 600 epochs end exactly at a cycle's end
(40 + 80 + 160 + 320). An optional linear warm-up (``train.warmup_steps``) scales the learning
rate over the first optimiser steps, and an optional final linear decay
(``train.final_decay_fraction``) over the last part of the run. ``config/train.yaml`` is the
recipe of the packaged weights.

The run folder holds::

    config.yaml     effective config (model, loss, pairs, train) and a record of the run options
    last.pt         full training state: every --checkpoint-every steps, at each epoch end, on stop
    best.pt         the state at the epoch end with the lowest validation Error(R)
    last_ema.pt     the moving average of the weights (with train.ema_decay), weights only
    train_log.csv   one row per optimiser step
    val_log.csv     one row per epoch
    tensorboard/    the same scalars for TensorBoard
    summary.json    where and why the run stopped

``--resume`` continues from ``RUN_DIR/last.pt`` (model, optimiser, scheduler, epoch and position
in it, RNG states, config) and starts a new run when there is none, so a job with a time cap
can run the same command again and again: ``--time-budget-min`` stops cleanly, checkpoint
written, when the budget is spent, and so does Ctrl-C or SIGTERM (at the end of the step in
progress; a second signal aborts at once, leaving the last checkpoint as it was). Under
``torchrun`` (``torchrun ... -m ropnet_core.training``) the run is data-parallel
(DistributedDataParallel; gloo on CPU, nccl on GPU); rank 0 writes the logs and checkpoints.

Modules: ``trainer`` (the generic loop), ``base`` (its set-up and checkpoints),
``schedule``, ``state`` (resume, RNG), ``loaders``, ``logs``, ``distributed``, ``ema``,
``signals``, ``step`` (one optimiser step, prefetch), ``ropnet`` (the pair data, curricula and
validation of ROPNet), ``weights`` (export, average), ``options`` and ``cli``.
"""

from __future__ import annotations

from ropnet_core.training.cli import (
    build_parser,
    config_from_args,
    load_yaml_overrides,
    main,
    merge_config,
)
from ropnet_core.training.ema import WeightAverage
from ropnet_core.training.logs import TrainSummary
from ropnet_core.training.options import ExperimentConfig, RunOptions
from ropnet_core.training.ropnet import VALIDATION_SEED, compile_model, scale_pair_rotations, train
from ropnet_core.training.schedule import final_decay_factor
from ropnet_core.training.signals import SignalStop
from ropnet_core.training.step import StepResult, prefetch, train_step
from ropnet_core.training.weights import average_weights, export_weights, weights_digest

__all__ = [
    'VALIDATION_SEED',
    'ExperimentConfig',
    'RunOptions',
    'SignalStop',
    'StepResult',
    'TrainSummary',
    'WeightAverage',
    'average_weights',
    'build_parser',
    'compile_model',
    'config_from_args',
    'export_weights',
    'final_decay_factor',
    'load_yaml_overrides',
    'main',
    'merge_config',
    'prefetch',
    'scale_pair_rotations',
    'train',
    'train_step',
    'weights_digest',
]
