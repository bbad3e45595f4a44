"""ROPNet's experiment on the generic loop: the pair data sets, the step's curricula and the
validation with the paper's metrics.

Data: the training split without the held-out categories (the paper's first 20 of ModelNet40;
``--train-categories all`` for all) as RPMNet pairs, augmented and re-drawn every epoch;
validation on a fixed set of pairs of the test split's unseen categories, with noise, on total
objects (TO), reporting the paper's metrics and the overlap precision of the CG head at
d = 0.05 after every epoch.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset, Subset

from ropnet_core import geometry
from ropnet_core.checkpoint import load_model
from ropnet_core.data.modelnet import load_split
from ropnet_core.data.pairs import PairDataset
from ropnet_core.data.procedural import ensure_dataset
from ropnet_core.device import batch_to_device
from ropnet_core.errors import InputError
from ropnet_core.inference import Predictions, predict, summarise_predictions
from ropnet_core.losses import ROPNetLoss
from ropnet_core.model import ROPNet, compile_network
from ropnet_core.training.base import StepCallback
from ropnet_core.training.distributed import run_in_group
from ropnet_core.training.logs import TrainSummary
from ropnet_core.training.options import ExperimentConfig, RunOptions
from ropnet_core.training.step import StepResult, train_step
from ropnet_core.training.trainer import Trainer
from ropnet_core.training.weights import copy_matching_weights

__all__ = [
    'TRAIN_FIELDS',
    'VALIDATION_SEED',
    'VAL_FIELDS',
    'ROPNetTrainer',
    'compile_model',
    'scale_pair_rotations',
    'train',
]

LOG = logging.getLogger(__name__)

VALIDATION_SEED = 20240
"""Seed of the fixed validation pairs, independent of the training seed so runs compare."""
TRAIN_FIELDS = (
    *('global_step', 'epoch', 'lr', 'points', 'rot_scale'),
    *('total', 'fin', 'init', 'ol', 'sim', 'grad_norm', 'skipped'),
    *('step_time_s', 'data_time_s', 'forward_s', 'backward_s', 'update_s'),
)
"""Columns of ``train_log.csv``; ``points`` is the source points per cloud of the batch,
``rot_scale`` the rotation curriculum's angle scale (1 when it is off), ``data_time_s`` the wait
for the batch (0 when the loader keeps up), ``step_time_s`` the rest of the step, of which
``forward_s`` (forward and loss), ``backward_s`` and ``update_s`` (clipping and the optimiser)
are :func:`~ropnet_core.training.step.train_step`'s parts and the remainder is the loop's own
work (moving the batch, the curriculum, logging)."""
_VAL_METRICS = (
    *('count', 'error_r_mean', 'error_r_median', 'error_t_mean', 'error_t_median'),
    *('mae_r_mean', 'mae_t_mean', 'recall_1deg', 'recall_5deg'),
    *('overlap_precision_cg', 'overlap_recall_cg', 'overlap_precision_tfmr'),
    *('overlap_recall_tfmr', 'time_s_mean'),
)
VAL_FIELDS = (
    *('epoch', 'global_step', 'train_loss', *_VAL_METRICS, 'lr'),
    *('ema_error_r_mean', 'ema_error_r_median', 'ema_error_t_mean', 'ema_overlap_precision_cg'),
)
"""Columns of ``val_log.csv``: the validation metrics of the weights, then (``ema_*``, empty
when ``train.ema_decay`` is 0) those of their moving average."""


def scale_pair_rotations(
    batch: Mapping[str, torch.Tensor], factor: float
) -> dict[str, torch.Tensor]:
    """The same pairs with every ground-truth rotation angle scaled by ``factor`` (a rotation
    curriculum): the target, the translation and the overlap labels are unchanged and the source
    is re-posed so that ``tgt ~ R' @ src' + t`` with ``R' = scale_rotation(R, factor)``.

    Args:
        batch: ``src`` (B, N, 6) xyz + normals, ``T_gt`` (B, 4, 4), and any other entries (kept).
        factor: angle scale in [0, 1].

    Returns:
        A new batch dict; the input is not modified.

    Raises:
        InputError: ``factor`` outside [0, 1].
    """
    if not 0.0 <= factor <= 1.0:
        raise InputError(f'rotation scale must be in [0, 1], got {factor}')
    out = dict(batch)
    if factor == 1.0:
        return out
    T_gt = batch['T_gt']
    rot = T_gt[:, :3, :3].double()
    scaled = geometry.scale_rotation(rot, factor)
    # src' = R'^T R src: the source points (and normals) seen from the smaller rotation.
    move = (scaled.transpose(1, 2) @ rot).to(batch['src'].dtype)
    src = batch['src']
    out['src'] = torch.cat(
        [src[..., :3] @ move.transpose(1, 2), src[..., 3:] @ move.transpose(1, 2)], dim=-1
    )
    T_new = T_gt.clone()
    T_new[:, :3, :3] = scaled.to(T_gt.dtype)
    out['T_gt'] = T_new
    return out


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


class ROPNetTrainer(Trainer):
    """ROPNet on RPMNet pairs: fewer points early, a rotation curriculum, the CG module alone
    first (``train.early_*``, ``train.rotation_curriculum_*``, ``train.cg_first_steps``), and
    validation with :func:`ropnet_core.inference.predict` on fixed pairs."""

    train_fields = TRAIN_FIELDS
    val_fields = VAL_FIELDS

    def check_config(self) -> None:
        """The loop's checks and those of ROPNet's curricula.

        Raises:
            InputError: ``--init-partial`` without ``--init-from``, or curriculum values out
                of range.
        """
        super().check_config()
        train_cfg = self.config.train
        if self.options.init_partial and self.options.init_from is None:
            raise InputError('--init-partial needs --init-from CKPT')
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

    # data

    def _resolve_data_dir(self) -> Path:
        data_dir = self.options.data_dir
        if data_dir is None:
            # Rank 0 generates the procedural dataset; the others wait and then read it.
            if self.dist.is_main:
                data_dir = ensure_dataset(progress=self.options.progress)
            self.dist.barrier()
            if not self.dist.is_main:
                data_dir = ensure_dataset()
        return Path(data_dir)

    def build_data(self) -> None:
        options = self.options
        self.data_dir = self._resolve_data_dir()
        if options.train_categories not in ('unseen_train', 'all'):
            raise InputError(
                f'train categories must be unseen_train or all, got {options.train_categories!r}'
            )
        pairs_cfg = self.config.pairs
        if options.num_points is not None:
            pairs_cfg = dataclasses.replace(pairs_cfg, num_points=options.num_points)
        train_shapes = load_split(
            self.data_dir, 'train', categories=options.train_categories, symmetric='TO'
        )
        seed = self.config.train.seed
        self.train_set = PairDataset(train_shapes, pairs_cfg, train=True, seed=seed)
        # The same pairs at fewer points for the first train.early_steps steps.
        self.early_set: PairDataset | None = None
        if self.config.train.early_steps > 0:
            early_cfg = dataclasses.replace(
                pairs_cfg, num_points=self.config.train.early_num_points
            )
            self.early_set = PairDataset(train_shapes, early_cfg, train=True, seed=seed)
        if len(self.train_set) == 0:
            raise InputError(f'the training split of {self.data_dir} holds no shapes')
        per_rank = math.ceil(len(self.train_set) / self.dist.world_size)
        self.steps_per_epoch = math.ceil(per_rank / self.config.train.batch_size)
        self.val_set = self._validation_set() if options.val_pairs > 0 else None

    def _validation_set(self) -> Dataset[Any]:
        """This rank's share of the fixed validation pairs.

        They are tuning pairs: test-partition shapes of the categories trained on (shapes the
        run never sees, of families it does), with noise and each pair in its own random world
        frame, so ``best.pt`` is chosen by the random-frame figure and the held-out categories
        choose nothing.
        """
        val_shapes = load_split(
            self.data_dir, 'test', categories=self.options.train_categories, symmetric='TO'
        )
        val_pairs = PairDataset(
            val_shapes,
            dataclasses.replace(self.config.pairs, noise=True, random_frame=True),
            train=False,
            seed=VALIDATION_SEED,
        )
        count = min(self.options.val_pairs, len(val_pairs))
        if count == 0:
            raise InputError(
                f'the test split of {self.data_dir} holds no shapes of the training '
                'categories to validate on; pass --val-pairs 0 to train without'
            )
        return Subset(val_pairs, range(self.dist.rank, count, self.dist.world_size))

    def epoch_dataset(self) -> tuple[Dataset[Any], int | None]:
        """The early (fewer points) pairs during ``train.early_steps``, then the full ones."""
        early_steps = self.config.train.early_steps
        if self.early_set is not None and self.progress.global_step < early_steps:
            self.early_set.set_epoch(self.progress.epoch)
            return self.early_set, early_steps
        self.train_set.set_epoch(self.progress.epoch)
        return self.train_set, None

    # model and step

    def build_model(self, state: dict[str, torch.Tensor] | None) -> ROPNet:
        """A new ROPNet holding ``state`` (resume), else ``--init-from``'s weights if given."""
        options = self.options
        model = ROPNet(self.config.model)
        if state is not None:
            model.load_state_dict(state)
        elif options.init_from is not None and options.init_partial:
            copied, kept = copy_matching_weights(model, load_model(options.init_from))
            if self.dist.is_main:
                LOG.info(
                    'new run initialised from %s: %d of %d tensors (%d parameters) copied, '
                    '%d keep their initialisation (first: %s)',
                    options.init_from,
                    len(copied),
                    len(copied) + len(kept),
                    sum(model.state_dict()[k].numel() for k in copied),
                    len(kept),
                    ', '.join(kept[:3]) or '-',
                )
        elif options.init_from is not None:
            model.load_state_dict(
                load_model(options.init_from, config=self.config.model).state_dict()
            )
            if self.dist.is_main:
                LOG.info('new run initialised from the weights of %s', options.init_from)
        self.loss_fn = ROPNetLoss(self.config.loss)
        return model

    def prepare_model(self) -> None:
        if self.options.compile:
            compile_model(self.raw_model, self.device)

    @property
    def has_unused_parameters(self) -> bool:
        # While the CG module trains alone the transformer gets no gradients.
        return self.config.train.cg_first_steps > 0

    def rotation_scale(self) -> float:
        """The rotation curriculum's angle scale at this step (1 once it is over or off)."""
        steps = self.config.train.rotation_curriculum_steps
        if steps <= 0 or self.progress.global_step >= steps:
            return 1.0
        start = self.config.train.rotation_curriculum_start
        return start + (1.0 - start) * self.progress.global_step / steps

    def train_batch(self, raw: Any) -> tuple[StepResult, dict[str, float]]:
        rot_scale = self.rotation_scale()
        batch = scale_pair_rotations(batch_to_device(raw, self.device), rot_scale)
        cg_only = self.progress.global_step < self.config.train.cg_first_steps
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
        return result, {'points': int(batch['src'].shape[1]), 'rot_scale': rot_scale}

    # validation and records

    @property
    def has_validation(self) -> bool:
        return self.val_set is not None

    def validate(self, model: ROPNet) -> dict[str, float]:
        """The paper's metrics of ``model`` on the validation pairs; every rank takes part, all
        get them."""
        assert self.val_set is not None
        loader = self.eval_loader(self.val_set, VALIDATION_SEED)
        local = predict(model, loader, self.device, bf16=self.config.train.bf16)
        self.model.train()
        if self.dist.enabled:
            local = Predictions.concatenate(self.dist.gather(local))
        return summarise_predictions(local)

    def run_record(self) -> dict[str, Any]:
        return {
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

    def report_epoch(
        self,
        epoch: int,
        train_loss: float,
        metrics: dict[str, float],
        ema_metrics: dict[str, float],
        improved: bool,
    ) -> None:
        if not metrics:
            LOG.info('epoch %d: loss %.4f', epoch, train_loss)
        else:
            LOG.info(
                'epoch %d: loss %.4f, val Error(R) %.3f deg (median %.3f), Error(t) '
                '%.4f, recall@5deg %.3f, overlap precision CG %.3f%s',
                *(epoch, train_loss, metrics['error_r_mean'], metrics['error_r_median']),
                *(metrics['error_t_mean'], metrics['recall_5deg']),
                metrics['overlap_precision_cg'],
                ' (best)' if improved else '',
            )
        if ema_metrics:
            LOG.info(
                'epoch %d: moving average of the weights: val Error(R) %.3f deg '
                '(median %.3f), Error(t) %.4f, overlap precision CG %.3f',
                *(epoch, ema_metrics['ema_error_r_mean'], ema_metrics['ema_error_r_median']),
                ema_metrics['ema_error_t_mean'],
                ema_metrics['ema_overlap_precision_cg'],
            )


def train(
    config: ExperimentConfig,
    options: RunOptions,
    stop: threading.Event | None = None,
    on_step: StepCallback | None = None,
) -> TrainSummary:
    """Train (or resume) a run; under torchrun every rank calls this.

    Args:
        config: the experiment; on resume its model section must equal the checkpoint's.
        options: run options.
        stop: once set (from a signal handler or another thread), the run stops at the end of
            the step in progress with ``last.pt`` written, ``stop_reason`` ``interrupted``; under
            DDP rank 0's event decides for every rank.
        on_step: called on every rank after each optimiser step with the global step and its
            :class:`~ropnet_core.training.step.StepResult` (after ``last.pt`` when one was due,
            before the stop check).

    Returns:
        :class:`~ropnet_core.training.logs.TrainSummary` (the same on every rank).

    Raises:
        InputError: bad options or config values.
        DatasetError: the dataset is missing or malformed.
        CheckpointError: ``last.pt`` cannot be resumed with this config.
    """
    return run_in_group(
        options.device,
        lambda distributed: ROPNetTrainer(config, options, distributed, stop, on_step).run(),
    )
