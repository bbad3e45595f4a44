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
import dataclasses
import json
import math
import os
import sys
from collections.abc import Callable, Collection, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from ropnet_core import geometry
from ropnet_core.atomic import atomic_open
from ropnet_core.checkpoint import default_checkpoint_path, load_model
from ropnet_core.config import PairConfig
from ropnet_core.data.modelnet import load_split
from ropnet_core.data.pairs import (
    PARTIALITIES,
    PairDataset,
    load_pairs,
    overlap_labels,
    pairs_in_random_frames,
)
from ropnet_core.data.procedural import ensure_dataset
from ropnet_core.device import batch_to_device, resolve_device
from ropnet_core.engine import Predictions, iterate_in_batches, predict, summarise_predictions
from ropnet_core.errors import InputError, RopnetError
from ropnet_core.metrics import registration_errors, rotation_error_about_axis, summarise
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


@dataclasses.dataclass(frozen=True)
class _PairSource:
    """Batches of pairs plus a one-line description for the table header, the clouds of pair i
    ((N, 6) source, (M, 6) target, for figures) and, for a dataset split, each pair's category
    name (input order) and the names of the symmetric ones."""

    batches: Iterable[Mapping[str, Any]]
    first_batch: Mapping[str, Any]
    description: str
    clouds: Callable[[int], tuple[np.ndarray, np.ndarray]]
    categories: list[str] | None = None
    symmetric: frozenset[str] = frozenset()


def _with_normals(points: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    """(P, N, 3) points and normals -> (P, N, 6); missing normals are estimated (PCA, k = 16)."""
    if normals is None:
        chunks = [
            geometry.estimate_normals(torch.from_numpy(points[i : i + 64])).numpy()
            for i in range(0, len(points), 64)
        ]
        normals = np.concatenate(chunks)
    return np.concatenate([points, normals], axis=-1).astype(np.float32)


def _pairs_file_source(
    path: Path, batch_size: int, frame_seed: int | None = None, frame_offset: float = 1.0
) -> _PairSource:
    """The pairs of a file; with ``frame_seed``, each in its random frame (random-frame
    protocol). Files with ``T_gt`` but no overlap labels get labels computed from their clouds
    (:func:`ropnet_core.data.pairs.overlap_labels`, noise included where the clouds have it)."""
    pairs = load_pairs(path)
    if frame_seed is not None:
        pairs = pairs_in_random_frames(pairs, frame_seed, frame_offset)
    arrays: dict[str, np.ndarray] = {
        'src': _with_normals(pairs.src, pairs.src_normals),
        'tgt': _with_normals(pairs.tgt, pairs.tgt_normals),
    }
    labels = 'no overlap labels'
    if pairs.T_gt is not None:
        arrays['T_gt'] = pairs.T_gt
        if pairs.overlap_src is not None:
            arrays['overlap_src'] = pairs.overlap_src
            labels = 'overlap labels from the file'
        else:
            threshold = PairConfig().overlap_threshold
            arrays['overlap_src'] = np.stack(
                [
                    overlap_labels(pairs.src[i], pairs.tgt[i], pairs.T_gt[i], threshold)[0]
                    for i in range(len(pairs))
                ]
            )
            labels = f'overlap labels computed (d = {threshold})'
    batches = list(iterate_in_batches(arrays, batch_size))
    normals = (
        'normals from the file'
        if pairs.src_normals is not None and pairs.tgt_normals is not None
        else 'estimated normals where missing'
    )
    frames = '' if frame_seed is None else f', random frames (seed {frame_seed})'
    return _PairSource(
        batches,
        batches[0],
        f'{len(pairs)} pairs from {path} ({normals}, {labels}{frames})',
        lambda i: (arrays['src'][i], arrays['tgt'][i]),
    )


def split_dataset(
    root: str | os.PathLike[str],
    partition: str = 'test',
    unseen: bool = True,
    symmetric: str = 'TO',
    noise: bool = False,
    seed: int = 0,
    num_points: int | None = None,
    random_frame: bool = False,
    frame_offset: float = PairConfig.random_frame_offset,
    partiality: str = PairConfig.partiality,
) -> PairDataset:
    """The test pairs ``ropnet-eval --data`` scores: RPMNet's protocol on a split, pair i from
    shape i mod S, each depending only on (seed, i).

    Args:
        root: dataset root in the ModelNet40 layout.
        partition: ``train`` or ``test``.
        unseen: only the held-out categories.
        symmetric: ``AO`` drops the symmetric categories, ``TO`` keeps them.
        noise: Gaussian noise on the clouds.
        seed: seed of the pairs.
        num_points: points per cloud before cropping (default the protocol's 1024).
        random_frame: the random-frame protocol: the same pairs, each in a random world frame.
        frame_offset: its offsets are U[-frame_offset, frame_offset] per axis.
        partiality: ``crop`` (the paper's), ``view`` or ``mixed``
            (:attr:`ropnet_core.config.PairConfig.partiality`).
    """
    shapes = load_split(
        root, partition, categories='unseen_test' if unseen else 'all', symmetric=symmetric
    )
    config = dataclasses.replace(
        PairConfig(),
        noise=noise,
        random_frame=random_frame,
        random_frame_offset=frame_offset,
        partiality=partiality,
    )
    if num_points is not None:
        config = dataclasses.replace(config, num_points=num_points)
    return PairDataset(shapes, config, train=False, seed=seed)


def _split_source(args: argparse.Namespace, random_frame: bool) -> _PairSource:
    root = ensure_dataset(progress=True) if args.data is None else args.data
    categories = 'unseen_test' if args.unseen else 'all'
    dataset = split_dataset(
        root,
        args.partition,
        args.unseen,
        args.symmetric,
        args.noise,
        args.seed,
        args.num_points,
        random_frame=random_frame,
        frame_offset=args.frame_offset,
        partiality=args.partiality,
    )
    shapes = dataset.shapes
    count = len(dataset) if args.count is None else min(args.count, len(dataset))
    if count == 0:
        raise InputError(
            f'{root}: the {args.partition} split ({categories}, {args.symmetric}) holds no shapes'
        )
    loader = DataLoader(
        Subset(dataset, range(count)),
        batch_size=args.batch_size,
        shuffle=False,
        num_workers=args.workers,
        generator=torch.Generator().manual_seed(args.seed),
    )
    first = next(iter(DataLoader(Subset(dataset, [0]), batch_size=1)))
    # PairDataset draws pair i from shape i mod S.
    pair_categories = [shapes.names[int(shapes.labels[i % len(shapes)])] for i in range(count)]
    symmetric = frozenset(
        shapes.names[int(label)] for label in np.unique(shapes.labels[shapes.symmetric_mask])
    )
    description = (
        f'{count} pairs of {root} ({args.partition}, '
        f'{"unseen categories" if args.unseen else "all categories"}, '
        f'{args.symmetric}, {"noise" if args.noise else "clean"}, {args.partiality}'
        f'{", random frames" if random_frame else ""})'
    )

    def clouds(index: int) -> tuple[np.ndarray, np.ndarray]:
        pair = dataset.pair(index)
        return pair.src, pair.tgt

    return _PairSource(loader, first, description, clouds, pair_categories, symmetric)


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
        :class:`ropnet_core.engine.Predictions` in input order.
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


def summarise_by_category(
    predictions: Predictions, categories: list[str], symmetric: Collection[str] = ()
) -> dict[str, dict[str, float]]:
    """The registration metrics of :func:`ropnet_core.metrics.summarise` per category.

    Args:
        predictions: with ground truth, P pairs.
        categories: P category names, the pairs' categories in input order.
        symmetric: the names of categories symmetric about the target frame's +y axis (surfaces
            of revolution); theirs also get ``error_r_axis_mean`` and ``error_r_axis_median``,
            Error(R) after the best turn about that axis
            (:func:`ropnet_core.metrics.rotation_error_about_axis`).

    Returns:
        One summary per category, in order of first appearance.

    Raises:
        InputError: no ground truth, or not one category per prediction.
    """
    if predictions.T_gt is None:
        raise InputError('per-category metrics need ground-truth transforms (T_gt)')
    if len(categories) != len(predictions):
        raise InputError(f'{len(categories)} categories for {len(predictions)} predictions')
    T_pred, T_gt = torch.from_numpy(predictions.T_pred), torch.from_numpy(predictions.T_gt)
    errors = registration_errors(T_pred, T_gt)
    names = np.asarray(categories)
    result = {}
    for name in dict.fromkeys(categories):
        mask = torch.from_numpy(names == name)
        result[name] = summarise(
            dataclasses.replace(
                errors,
                **{
                    field.name: getattr(errors, field.name)[mask]
                    for field in dataclasses.fields(errors)
                },
            )
        )
        if name in symmetric:
            about_axis = rotation_error_about_axis(T_pred[mask], T_gt[mask])
            result[name]['error_r_axis_mean'] = float(about_axis.mean())
            result[name]['error_r_axis_median'] = float(about_axis.median())
    return result


def format_category_table(by_category: Mapping[str, Mapping[str, float]]) -> str:
    """One row per category: pairs, Error(R) mean and median, Error(t) mean, recall at 5 deg
    and, for symmetric categories, the mean Error(R) after the best turn about the axis."""
    header = (
        f'{"category":16}{"pairs":>6}{"Error(R)":>10}{"median":>9}{"Error(t)":>10}'
        f'{"< 5 deg":>9}{"about axis":>12}'
    )
    lines = [header]
    for name, row in by_category.items():
        axis = f'{row["error_r_axis_mean"]:12.3f}' if 'error_r_axis_mean' in row else f'{"-":>12}'
        lines.append(
            f'{name:16}{int(row["count"]):6d}{row["error_r_mean"]:10.3f}'
            f'{row["error_r_median"]:9.3f}{row["error_t_mean"]:10.4f}'
            f'{100 * row["recall_5deg"]:8.1f}%{axis}'
        )
    if any('error_r_axis_mean' in row for row in by_category.values()):
        lines.append(
            '(about axis: mean Error(R) after the best turn about +y, for the symmetric '
            'categories, whose turn about it the clouds do not show)'
        )
    return '\n'.join(lines)


def _finite_or_none(value: Any) -> Any:
    """JSON has no NaN or infinity: such floats become null, also inside nested mappings."""
    if isinstance(value, Mapping):
        return {key: _finite_or_none(item) for key, item in value.items()}
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _cell(summary: Mapping[str, float], key: str, digits: int) -> str:
    value = summary.get(key)
    return f'{value:>10.{digits}f}' if value is not None else f'{"-":>10}'


def format_table(summary: Mapping[str, float], description: str = '') -> str:
    """The paper's columns (means and medians), recalls, overlap precision and latency.

    Args:
        summary: the output of :func:`ropnet_core.engine.summarise_predictions`.
        description: a header line (which pairs, which checkpoint).
    """
    lines = [description] if description else []
    if 'error_r_mean' in summary:
        lines += [
            f'{"":8}{"Error(R)":>10}{"Error(t)":>10}{"MAE(R)":>10}{"MAE(t)":>10}',
            f'{"mean":8}'
            + ''.join(
                _cell(summary, k, d)
                for k, d in (
                    ('error_r_mean', 4),
                    ('error_t_mean', 5),
                    ('mae_r_mean', 4),
                    ('mae_t_mean', 5),
                )
            ),
            f'{"median":8}'
            + ''.join(
                _cell(summary, k, d)
                for k, d in (
                    ('error_r_median', 4),
                    ('error_t_median', 5),
                    ('mae_r_median', 4),
                    ('mae_t_median', 5),
                )
            ),
            (
                f'recall: {100 * summary["recall_1deg"]:.1f} % under 1 deg, '
                f'{100 * summary["recall_5deg"]:.1f} % under 5 deg (Error(R) in deg)'
            ),
        ]
    else:
        lines.append('no ground truth (T_gt) for these pairs: predictions only')
    if 'overlap_precision_cg' in summary:
        lines.append(
            f'overlap precision / recall (d = 0.05): CG {summary["overlap_precision_cg"]:.3f} / '
            f'{summary["overlap_recall_cg"]:.3f}, TFMR {summary["overlap_precision_tfmr"]:.3f}'
            f' / {summary["overlap_recall_tfmr"]:.3f}'
        )
    if 'overlap_auc' in summary:
        lines.append(
            f'overlap score ROC AUC: {summary["overlap_auc"]:.3f} pooled, '
            f'{summary["overlap_auc_pair_mean"]:.3f} mean over pairs (0.5 = chance)'
        )
    lines.append(
        f'latency per pair: mean {1e3 * summary["time_s_mean"]:.2f} ms, median '
        f'{1e3 * summary["time_s_median"]:.2f} ms ({int(summary["count"])} pairs)'
    )
    return '\n'.join(lines)


_PROTOCOL_ROWS = (
    ('Error(R) mean', 'error_r_mean', 4),
    ('Error(R) median', 'error_r_median', 4),
    ('Error(t) mean', 'error_t_mean', 5),
    ('Error(t) median', 'error_t_median', 5),
    ('MAE(R) mean', 'mae_r_mean', 4),
    ('MAE(t) mean', 'mae_t_mean', 5),
    ('recall < 1 deg', 'recall_1deg', 3),
    ('recall < 5 deg', 'recall_5deg', 3),
    ('overlap AUC', 'overlap_auc', 3),
    ('overlap AUC/pair', 'overlap_auc_pair_mean', 3),
    ('precision CG', 'overlap_precision_cg', 3),
    ('latency (ms)', 'time_s_mean', 2),
)


def format_protocol_table(paper: Mapping[str, Any], random_frame: Mapping[str, Any]) -> str:
    """The paper protocol's and the random-frame protocol's metrics side by side, with the
    ratio random-frame / paper (1 = no change; above 1 for an error: worse in random frames).

    Args:
        paper: :func:`ropnet_core.engine.summarise_predictions` of the paper protocol.
        random_frame: that of the random-frame protocol (the same pairs in random frames).
    """
    lines = [f'{"":18}{"paper":>12}{"random frame":>14}{"ratio":>9}']
    for label, key, digits in _PROTOCOL_ROWS:
        if key not in paper or key not in random_frame:
            continue
        scale = 1e3 if key == 'time_s_mean' else 1.0
        a, b = scale * float(paper[key]), scale * float(random_frame[key])
        ratio = f'{b / a:9.2f}' if a != 0.0 and math.isfinite(a) and math.isfinite(b) else '-'
        lines.append(f'{label:18}{a:12.{digits}f}{b:14.{digits}f}{ratio:>9}')
    return '\n'.join(lines)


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


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``ropnet-eval``."""
    parser = argparse.ArgumentParser(
        prog='ropnet-eval', description="Evaluate a ROPNet checkpoint with the paper's metrics."
    )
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
    parser.add_argument(
        '--iters',
        type=_positive_int,
        default=None,
        help='TFMR iterations (default: the test-time value, 2)',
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
    return parser


def _protocols(args: argparse.Namespace) -> list[tuple[str, bool]]:
    """(name, random frame) of each protocol to run, in the order of the output."""
    if args.both_protocols:
        return [('paper', False), ('random_frame', True)]
    return [('random_frame', True)] if args.random_frame else [('paper', False)]


def _source(args: argparse.Namespace, random_frame: bool) -> _PairSource:
    if args.pairs is not None:
        frame_seed = args.seed if random_frame else None
        return _pairs_file_source(args.pairs, args.batch_size, frame_seed, args.frame_offset)
    return _split_source(args, random_frame)


def _sibling(path: Path, suffix: str) -> Path:
    """``pred.npz`` -> ``pred_random_frame.npz``."""
    return path.with_name(f'{path.stem}_{suffix}{path.suffix}')


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ropnet-eval``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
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
    try:
        device = resolve_device(args.device)
        model = load_model(args.checkpoint, device=device)
        checkpoint = args.checkpoint or default_checkpoint_path()
        iters = args.iters or model.config.tfmr.iters_test
        results: dict[str, tuple[_PairSource, Predictions, dict[str, Any]]] = {}
        progress = not args.no_progress and sys.stderr.isatty()
        for name, random_frame in _protocols(args):
            source = _source(args, random_frame)
            batches = source.batches
            if progress:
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
            print(
                format_table(
                    summary,
                    f'{source.description}\ncheckpoint {checkpoint}, '
                    f'{iters} TFMR iterations, {device}, batch size '
                    f'{args.batch_size}',
                )
            )
            if 'by_category' in summary:
                print(format_category_table(summary['by_category']))
            results[name] = (source, predictions, summary)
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
            text = json.dumps(_finite_or_none(summary), indent=2) + '\n'
            if str(args.json) == '-':
                sys.stdout.write(text)
            else:
                Path(args.json).parent.mkdir(parents=True, exist_ok=True)
                with atomic_open(args.json, 'w') as handle:
                    handle.write(text)
    except RopnetError as err:
        print(f'ropnet-eval: error: {err}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
