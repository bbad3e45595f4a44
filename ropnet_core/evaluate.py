"""``ropnet-eval``: the paper's table for a checkpoint, on a dataset split or on a pairs file.

Two inputs:

* ``--pairs FILE.npz``: fixed pairs (``ropnet-make-pairs`` writes them); metrics need ``T_gt``
  in the file, predictions are written either way;
* ``--data DIR``: pairs drawn from a split in the ModelNet40 layout with RPMNet's protocol
  (``--unseen`` for the held-out categories, ``--symmetric AO|TO``, ``--noise``, ``--count``);
  without either, the procedural dataset (generated if missing).

It prints Error(R), Error(t), MAE(R), MAE(t) (means, as in the paper's tables) with the medians
of the isotropic errors, recall at 1 and 5 degrees, the overlap precision and recall (d = 0.05)
of the CG head and of TFMR where labels exist, and the per-pair latency of the forward pass
(batch size 1 by default, after an untimed warm-up). On a dataset split, ``--by-category``
adds the registration metrics of each category (which families carry the mean) and, for the
symmetric ones, the Error(R) left after the best turn about their axis (+y), a turn that no
cloud shows. ``--output PRED.npz`` writes ``T_pred`` (P, 4, 4), mapping each source into its
target, and ``time_s`` (P,), in input order; ``--json PATH`` writes the summary. Missing or
malformed files give a message and exit status 2.

Where labels exist it also prints the ROC AUC of the CG head's continuous overlap scores
(``overlap_auc``, all points pooled, and ``overlap_auc_pair_mean``). A pairs file without
labels but with ``T_gt`` gets them from its clouds (a neighbour within 0.05 under ``T_gt``).

Protocols: ``--random-frame`` scores the same pairs each in its own random world frame (a split's
pairs with ``PairConfig.random_frame``; a file's pair i in the frame drawn from (``--seed``, i),
``T_gt`` conjugated); ``--both-protocols`` runs the paper's protocol and that one and prints
them side by side with the ratio (``--output`` then also writes ``PRED_random_frame.npz`` and
the JSON summary nests the random-frame one under ``random_frame``). ``--partiality view``
makes a split's pairs from two camera views instead of random-plane crops. ``--figure DIR``
draws the first ``--figure-count`` pairs aligned by the prediction (``pair_000.png``, ...).

On a terminal, a progress bar over the batches goes to stderr (none when stderr is piped or
with ``--no-progress``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ropnet_core.atomic import atomic_open
from ropnet_core.checkpoint import default_checkpoint_path, load_model
from ropnet_core.config import PairConfig
from ropnet_core.data.pairs import PARTIALITIES
from ropnet_core.device import batch_to_device, resolve_device
from ropnet_core.errors import InputError, RopnetError
from ropnet_core.eval_sources import PairSource, pair_source, split_dataset
from ropnet_core.eval_tables import (
    finite_or_none,
    format_category_table,
    format_protocol_table,
    format_table,
    summarise_by_category,
)
from ropnet_core.inference import Predictions, predict, summarise_predictions
from ropnet_core.model import ROPNet

__all__ = [
    'build_parser',
    'evaluate',
    'format_category_table',
    'format_protocol_table',
    'format_table',
    'main',
    'split_dataset',
    'summarise_by_category',
    'write_figures',
    'write_predictions',
]


def evaluate(
    model: ROPNet,
    batches: Iterable[Mapping[str, Any]],
    device: torch.device,
    num_iters: int | None = None,
    bf16: bool = False,
    warmup: int = 1,
    warmup_batch: Mapping[str, Any] | None = None,
) -> Predictions:
    """Predict every pair after ``warmup`` untimed forward passes on ``warmup_batch``.

    Args:
        model: the network (put in eval mode).
        batches: batches of ``src``/``tgt`` (and ``T_gt``, ``overlap_src``).
        device: where to run.
        num_iters: TFMR iterations (``None``: the model's test-time default).
        bf16: bfloat16 autocast.
        warmup: untimed passes first, so one-off set-up costs stay out of the latency.
        warmup_batch: the batch for them (needed when ``warmup`` > 0).

    Returns:
        :class:`ropnet_core.inference.Predictions` in input order.
    """
    if warmup > 0:
        if warmup_batch is None:
            raise InputError('warmup needs a warmup_batch')
        batch = batch_to_device(warmup_batch, device)
        model.eval()
        with torch.inference_mode():
            for _ in range(warmup):
                model(batch['src'], batch['tgt'], num_iters=num_iters, target_overlap=False)
    return predict(model, batches, device, num_iters=num_iters, bf16=bf16)


def write_predictions(path: str | os.PathLike[str], predictions: Predictions) -> Path:
    """Write ``T_pred`` (P, 4, 4) float64 and ``time_s`` (P,) float64 to an NPZ, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path) as handle:
        np.savez(handle, T_pred=predictions.T_pred, time_s=predictions.time_s)
    return path


def write_figures(
    folder: str | os.PathLike[str], source: Any, predictions: Predictions, count: int
) -> list[Path]:
    """PNGs of the first ``count`` pairs, aligned by the prediction (``pair_000.png``, ...).

    Args:
        folder: created if missing.
        source: gives each pair's clouds by index (``source.clouds(i)``).
        predictions: the predictions of those pairs (scores, labels when known).
        count: at most this many pairs.

    Returns:
        The files written.
    """
    from ropnet_core.plots import overlap_figure  # matplotlib only when figures are asked for

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for i in range(min(count, len(predictions))):
        src, tgt = source.clouds(i)
        scores = None if predictions.overlap_score is None else predictions.overlap_score[i]
        truth = None if predictions.overlap_gt is None else predictions.overlap_gt[i]
        if scores is not None:
            scores = scores[: len(src)]
        if truth is not None:
            truth = truth[: len(src)]
        written.append(
            overlap_figure(
                src[:, :3],
                tgt[:, :3],
                predictions.T_pred[i],
                scores,
                truth,
                folder / f'pair_{i:03d}.png',
                title=f'pair {i}',
            )
        )
    return written


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be >= 1, got {value}')
    return value


def _add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """The checkpoint and the pairs: a pairs file or a split of a dataset."""
    parser.add_argument(
        '--checkpoint',
        type=Path,
        default=None,
        help=f'checkpoint file (default: the packaged {default_checkpoint_path().name})',
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument(
        '--pairs', type=Path, default=None, help='pairs NPZ (src, tgt, optional normals and T_gt)'
    )
    source.add_argument(
        '--data',
        type=Path,
        default=None,
        help='dataset root in the ModelNet40 layout (default without --pairs: '
        'the procedural dataset)',
    )
    parser.add_argument('--partition', choices=('train', 'test'), default='test')
    parser.add_argument(
        '--unseen',
        action='store_true',
        help='only the held-out categories (unseen-category protocol)',
    )
    parser.add_argument(
        '--symmetric',
        choices=('AO', 'TO'),
        default='TO',
        help='AO drops symmetric categories, TO keeps all objects',
    )
    parser.add_argument('--noise', action='store_true', help='Gaussian noise on the clouds')
    parser.add_argument(
        '--count', type=_positive_int, default=None, help='evaluate the first N pairs of the split'
    )
    parser.add_argument(
        '--seed',
        type=int,
        default=0,
        help='seed of the split pairs, and of the random frames of a pairs file',
    )


def _add_protocol_arguments(parser: argparse.ArgumentParser) -> None:
    """The protocols: random frames, partiality, cloud size."""
    parser.add_argument(
        '--random-frame',
        action='store_true',
        help='random-frame protocol: every pair in its own random world frame (T_gt conjugated)',
    )
    parser.add_argument(
        '--both-protocols',
        action='store_true',
        help="the paper's protocol and the random-frame one, then both side by side",
    )
    parser.add_argument(
        '--frame-offset',
        type=float,
        default=PairConfig.random_frame_offset,
        help='random frames: offsets U[-X, X] per axis '
        f'(default {PairConfig.random_frame_offset})',
    )
    parser.add_argument(
        '--partiality',
        choices=PARTIALITIES,
        default=PairConfig.partiality,
        help="with --data: crop (the paper's random plane), view (what a camera sees) or mixed",
    )
    parser.add_argument(
        '--num-points',
        type=_positive_int,
        default=None,
        help='points per cloud before cropping (default 1024)',
    )


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """How the network runs: iterations, device, batches, warm-up."""
    parser.add_argument(
        '--iters',
        type=_positive_int,
        default=None,
        help="TFMR iterations (default: the checkpoint's test-time value, 3 for the packaged one)",
    )
    parser.add_argument('--device', default='auto', help='auto, cpu, cuda or cuda:N')
    parser.add_argument(
        '--batch-size',
        type=_positive_int,
        default=1,
        help='pairs per forward pass (latency is per pair)',
    )
    parser.add_argument('--workers', type=int, default=0, help='DataLoader workers')
    parser.add_argument('--bf16', action='store_true', help='bfloat16 autocast')
    parser.add_argument('--warmup', type=int, default=1, help='untimed forward passes first')


def _add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """What is written besides the table: categories, files, progress."""
    parser.add_argument(
        '--by-category', action='store_true', help='with --data: also the metrics of each category'
    )
    parser.add_argument(
        '--output',
        type=Path,
        default=None,
        help='write T_pred (P, 4, 4) and time_s (P,) to this NPZ',
    )
    parser.add_argument(
        '--json',
        type=Path,
        default=None,
        help="write the summary as JSON to this file ('-': standard output)",
    )
    parser.add_argument(
        '--figure',
        type=Path,
        default=None,
        metavar='DIR',
        help='write PNGs of the first pairs (aligned by the prediction, source coloured by '
        'overlap score) to this folder',
    )
    parser.add_argument(
        '--figure-count',
        type=_positive_int,
        default=4,
        help='pairs drawn with --figure (default 4)',
    )
    parser.add_argument(
        '--no-progress',
        action='store_true',
        help='no progress bar (there is none anyway unless stderr is a terminal)',
    )


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``ropnet-eval``."""
    parser = argparse.ArgumentParser(
        prog='ropnet-eval', description="Evaluate a ROPNet checkpoint with the paper's metrics."
    )
    _add_input_arguments(parser)
    _add_protocol_arguments(parser)
    _add_run_arguments(parser)
    _add_output_arguments(parser)
    return parser


def _protocols(args: argparse.Namespace) -> list[tuple[str, bool]]:
    """(name, random frame) of each protocol to run, in the order of the output."""
    if args.both_protocols:
        return [('paper', False), ('random_frame', True)]
    return [('random_frame', True)] if args.random_frame else [('paper', False)]


def _sibling(path: Path, suffix: str) -> Path:
    """``pred.npz`` -> ``pred_random_frame.npz``."""
    return path.with_name(f'{path.stem}_{suffix}{path.suffix}')


def _check_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Exit through ``parser.error`` on a combination of arguments that cannot run."""
    if args.workers < 0 or args.warmup < 0:
        parser.error('--workers and --warmup must be >= 0')
    if args.by_category and args.pairs is not None:
        parser.error(
            '--by-category needs a dataset split (--data): a pairs file names no categories'
        )
    if args.pairs is not None and args.partiality != PairConfig.partiality:
        parser.error('--partiality makes pairs from a split (--data): a pairs file has its own')
    if args.random_frame and args.both_protocols:
        parser.error('--both-protocols already runs the random-frame protocol')
    if args.seed < 0 or not args.frame_offset >= 0.0:
        parser.error('--seed and --frame-offset must be >= 0')


def _run_protocol(
    args: argparse.Namespace,
    model: ROPNet,
    device: torch.device,
    name: str,
    random_frame: bool,
    header: str,
) -> tuple[PairSource, Predictions, dict[str, Any]]:
    """Score one protocol's pairs and print its tables (``header``: checkpoint, iterations)."""
    source = pair_source(args, random_frame)
    batches = source.batches
    if not args.no_progress and sys.stderr.isatty():
        # tqdm works between the timed forward passes: the latency is unchanged.
        label = f'{name.replace("_", "-")} protocol'
        batches = tqdm(batches, desc=label, unit='batch', file=sys.stderr)
    predictions = evaluate(
        model,
        batches,
        device,
        num_iters=args.iters,
        bf16=args.bf16,
        warmup=args.warmup,
        warmup_batch=source.first_batch,
    )
    summary: dict[str, Any] = dict(summarise_predictions(predictions))
    if args.by_category and source.categories is not None:
        summary['by_category'] = summarise_by_category(
            predictions, source.categories, source.symmetric
        )
    print(format_table(summary, f'{source.description}\n{header}'))
    if 'by_category' in summary:
        print(format_category_table(summary['by_category']))
    return source, predictions, summary


def _write_outputs(
    args: argparse.Namespace,
    results: Mapping[str, tuple[PairSource, Predictions, dict[str, Any]]],
) -> None:
    """The protocol table, predictions, figures and JSON summary the arguments ask for."""
    first, *others = results
    if args.both_protocols:
        print(format_protocol_table(results['paper'][2], results['random_frame'][2]))
    if args.output is not None:
        for name in results:
            path = args.output if name == first else _sibling(args.output, name)
            write_predictions(path, results[name][1])
            print(f'predictions ({name.replace("_", "-")} protocol) written to {path}')
    if args.figure is not None:
        written = write_figures(
            args.figure, results[first][0], results[first][1], args.figure_count
        )
        print(f'{len(written)} figures written to {args.figure}')
    if args.json is not None:
        summary = dict(results[first][2])
        for name in others:
            summary[name] = results[name][2]
        text = json.dumps(finite_or_none(summary), indent=2) + '\n'
        if str(args.json) == '-':
            sys.stdout.write(text)
        else:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            with atomic_open(args.json, 'w') as handle:
                handle.write(text)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ropnet-eval``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_arguments(parser, args)
    try:
        device = resolve_device(args.device)
        model = load_model(args.checkpoint, device=device)
        checkpoint = args.checkpoint or default_checkpoint_path()
        iters = args.iters or model.config.tfmr.iters_test
        header = (
            f'checkpoint {checkpoint}, {iters} TFMR iterations, {device}, batch size '
            f'{args.batch_size}'
        )
        results = {
            name: _run_protocol(args, model, device, name, random_frame, header)
            for name, random_frame in _protocols(args)
        }
        _write_outputs(args, results)
    except RopnetError as err:
        print(f'ropnet-eval: error: {err}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
