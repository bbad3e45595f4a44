"""``ropnet-train``: the command line, and the config merged from defaults, YAML and flags.

The config of a run is the defaults (with ``--resume``, the config stored in ``last.pt``), then
the YAML file of ``--config`` (``config/train.yaml`` is the recipe of the packaged weights),
then the flags ``--epochs``, ``--batch-size``, ``--lr``, ``--seed`` and ``--bf16``.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from ropnet_core.config import config_from_dict, config_to_dict
from ropnet_core.errors import InputError, RopnetError
from ropnet_core.training.options import ExperimentConfig, RunOptions
from ropnet_core.training.ropnet import train
from ropnet_core.training.signals import SignalStop
from ropnet_core.training.state import stored_config

__all__ = ['build_parser', 'config_from_args', 'load_yaml_overrides', 'main', 'merge_config']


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


def _add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Where the data, the run and the config come from; the config flags."""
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


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Device, workers, limits, validation and checkpoints."""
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


def _add_start_arguments(parser: argparse.ArgumentParser) -> None:
    """How the run starts, what it shows and how it runs."""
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


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``ropnet-train``."""
    parser = argparse.ArgumentParser(
        prog='ropnet-train',
        description='Train ROPNet (paper defaults). Resumable; data-parallel under torchrun.',
    )
    _add_config_arguments(parser)
    _add_run_arguments(parser)
    _add_start_arguments(parser)
    return parser


def config_from_args(args: argparse.Namespace) -> ExperimentConfig:
    """Defaults (or, with ``--resume``, the checkpoint's config), then YAML, then flags."""
    base = ExperimentConfig()
    if args.resume:
        stored = stored_config(args.run_dir)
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


def _check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Exit with a usage error on counts out of range."""
    for name, value in (
        ('--workers', args.workers),
        ('--val-pairs', args.val_pairs),
        ('--checkpoint-every', args.checkpoint_every),
    ):
        if value < 0:
            parser.error(f'{name} must be >= 0')
    if args.num_points is not None and args.num_points < 1:
        parser.error('--num-points must be >= 1')


def options_from_args(args: argparse.Namespace) -> RunOptions:
    """The :class:`~ropnet_core.training.options.RunOptions` of parsed arguments."""
    return RunOptions(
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


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ropnet-train``; returns the exit status (128 + the signal's number
    after a stop by Ctrl-C or SIGTERM, as a shell reports a job the signal ended)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format='%(asctime)s %(levelname)s %(name)s: %(message)s'
    )
    _check_args(parser, args)
    try:
        config = config_from_args(args)
        options = options_from_args(args)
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
