"""``ropnet-make-pairs``: fixed test pairs of a dataset split, written to a pairs file.

Command line: ``ropnet-make-pairs --dataset DIR --partition test --categories unseen_test
--symmetric TO [--noise] [--count N] [--random-frame [--frame-offset X]] [--partiality
crop|view|mixed [--view-fraction F]] --output pairs.npz``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ropnet_core.config import PairConfig
from ropnet_core.data.modelnet import (
    CATEGORY_SPLITS,
    PARTITIONS,
    SYMMETRY_SPLITS,
    load_split,
)
from ropnet_core.data.pair_dataset import PairDataset
from ropnet_core.data.pair_protocol import PARTIALITIES, Pair, check_pair_config
from ropnet_core.data.pairs_file import save_pairs
from ropnet_core.data.procedural import default_dataset_dir
from ropnet_core.errors import DatasetError, InputError, RopnetError

__all__ = ['main']


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='ropnet-make-pairs',
        description='Make fixed registration pairs (RPMNet protocol) from a dataset split.',
    )
    parser.add_argument(
        '--dataset',
        type=Path,
        default=None,
        help=f'dataset folder in the ModelNet40 HDF5 layout (default: {default_dataset_dir()})',
    )
    parser.add_argument('--partition', choices=PARTITIONS, default='test')
    parser.add_argument('--categories', choices=CATEGORY_SPLITS, default='all')
    parser.add_argument('--symmetric', choices=SYMMETRY_SPLITS, default='TO')
    parser.add_argument('--noise', action='store_true', help='add clipped Gaussian noise')
    parser.add_argument(
        '--count',
        type=int,
        default=None,
        help='number of pairs (default: one per shape; more cycle the shapes)',
    )
    parser.add_argument('--seed', type=int, default=0, help='pair seed (>= 0)')
    parser.add_argument(
        '--random-frame',
        action='store_true',
        help='put each pair in its own random world frame (drawn from the seed)',
    )
    parser.add_argument(
        '--frame-offset',
        type=float,
        default=PairConfig.random_frame_offset,
        help='with --random-frame: frame offsets U[-X, X] per axis '
        f'(default {PairConfig.random_frame_offset})',
    )
    parser.add_argument(
        '--partiality',
        choices=PARTIALITIES,
        default=PairConfig.partiality,
        help="crop: the paper's random plane; view: what a camera sees; mixed: both",
    )
    parser.add_argument(
        '--view-fraction',
        type=float,
        default=PairConfig.view_fraction,
        help=f'with --partiality mixed: share of view pairs (default {PairConfig.view_fraction})',
    )
    parser.add_argument('--output', type=Path, required=True, help='output .npz file')
    return parser


def _write(path: Path, made: list[Pair]) -> None:
    """Save the pairs, xyz and normals split, to the pairs file at ``path``."""
    save_pairs(
        path,
        src=np.stack([p.src[:, :3] for p in made]),
        tgt=np.stack([p.tgt[:, :3] for p in made]),
        T_gt=np.stack([p.T_gt for p in made]),
        src_normals=np.stack([p.src[:, 3:] for p in made]),
        tgt_normals=np.stack([p.tgt[:, 3:] for p in made]),
        overlap_src=np.stack([p.overlap_src for p in made]),
        overlap_tgt=np.stack([p.overlap_tgt for p in made]),
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``ropnet-make-pairs``: write fixed test pairs of a dataset split; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        if args.count is not None and args.count < 1:
            raise InputError(f'--count must be >= 1, got {args.count}')
        config = PairConfig(
            noise=args.noise,
            random_frame=args.random_frame,
            random_frame_offset=args.frame_offset,
            partiality=args.partiality,
            view_fraction=args.view_fraction,
        )
        check_pair_config(config)
        dataset = args.dataset if args.dataset is not None else default_dataset_dir()
        shapes = load_split(dataset, args.partition, args.categories, args.symmetric)
        if len(shapes) == 0:
            raise DatasetError(
                f'{dataset}: split {args.partition}/{args.categories}/'
                f'{args.symmetric} holds no shapes'
            )
        pairs = PairDataset(shapes, config, train=False, seed=args.seed, num_pairs=args.count)
        made = [pairs.pair(i) for i in range(len(pairs))]
        _write(args.output, made)
    except (RopnetError, OSError) as err:
        print(f'ropnet-make-pairs: error: {err}', file=sys.stderr)
        return 2
    extras = [args.partiality] + ['noise'] * args.noise + ['random frames'] * args.random_frame
    print(
        f'wrote {len(made)} pairs ({args.partition}/{args.categories}/{args.symmetric}, '
        f'{", ".join(extras)}) to {args.output}'
    )
    return 0
