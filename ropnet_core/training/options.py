"""What a training run is given: the experiment's config sections and the options of one
invocation."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ropnet_core.config import LossConfig, ModelConfig, PairConfig, TrainConfig

__all__ = ['ExperimentConfig', 'RunOptions']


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
            (:func:`ropnet_core.training.step.prefetch`), off the critical path; the batches
            and hence the training are the same either way. Off by default: on a 2-core CPU,
            with both cores in the step, the thread hid the 15 ms of pair generation but
            slowed the step by more (interleaved A/B over 80 steps each: 622 / 600 ms with it,
            612 / 582 ms without).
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
