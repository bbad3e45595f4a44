"""Error against the number of TFMR iterations at test time (the paper's Fig. "iterations").

Each checkpoint registers the pairs of a dataset split once with ``--max-iters`` TFMR
iterations; the model returns the transform after every iteration (``transforms[0]`` is the
CG module's T0), so one forward pass scores every count from 0 (the CG module alone) to the
maximum. The paper trains with one iteration and tests with two ("considering the running
time"); its figure shows the error still falling after two. Writes a JSON of the paper's
metrics per iteration count and a PNG of Error(R) mean and median and Error(t) mean against it.

    python benchmarks/bench_iterations.py --checkpoint ropnet_core/weights/ropnet_default.pt \\
        --symmetric TO --noise --max-iters 6 --output runs/figures/iterations.png
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Subset

from ropnet_core.checkpoint import default_checkpoint_path, load_model
from ropnet_core.errors import RopnetError
from ropnet_core.evaluate import split_dataset
from ropnet_core.metrics import registration_errors, summarise


def iteration_errors(
    model: torch.nn.Module, loader: DataLoader, max_iters: int
) -> tuple[list[dict[str, float]], float]:
    """The paper's metrics after each of 0..``max_iters`` TFMR iterations.

    Args:
        model: the network.
        loader: batches with ``src`` (B, N, 6), ``tgt`` (B, M, 6) and ``T_gt`` (B, 4, 4).
        max_iters: the most iterations.

    Returns:
        ``max_iters + 1`` summaries (:func:`ropnet_core.metrics.summarise`), index 0 the CG
        module alone, and the seconds the forward passes took.
    """
    model.eval()
    per_iteration: list[list] = [[] for _ in range(max_iters + 1)]
    seconds = 0.0
    with torch.inference_mode():
        for batch in loader:
            start = time.perf_counter()
            output = model(batch['src'], batch['tgt'], num_iters=max_iters, target_overlap=False)
            seconds += time.perf_counter() - start
            for errors, T_pred in zip(per_iteration, output.transforms):
                errors.append(registration_errors(T_pred, batch['T_gt']))
    return [summarise(errors) for errors in per_iteration], seconds


def plot(curves: dict[str, list[dict[str, float]]], default_iters: int, output: Path) -> None:
    """Two panels, Error(R) (mean solid, median dashed) and Error(t) mean, per curve."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(10, 4), layout='constrained')
    FigureCanvasAgg(figure)
    rotation_axes, translation_axes = figure.subplots(1, 2)
    for index, (label, rows) in enumerate(curves.items()):
        counts = list(range(len(rows)))
        colour = f'C{index}'
        rotation_axes.plot(
            counts,
            [r['error_r_mean'] for r in rows],
            '-o',
            color=colour,
            ms=3,
            label=f'{label} mean',
        )
        rotation_axes.plot(
            counts,
            [r['error_r_median'] for r in rows],
            '--s',
            color=colour,
            ms=3,
            label=f'{label} median',
        )
        translation_axes.plot(
            counts, [r['error_t_mean'] for r in rows], '-o', color=colour, ms=3, label=label
        )
    rotation_axes.set(
        xlabel='TFMR iterations (0: CG module alone)',
        ylabel='Error(R) (deg)',
        title='rotation error',
    )
    translation_axes.set(
        xlabel='TFMR iterations (0: CG module alone)',
        ylabel='Error(t)',
        title='translation error (mean)',
    )
    for axes in (rotation_axes, translation_axes):
        axes.axvline(default_iters, color='grey', ls=':', lw=1)
        axes.set_yscale('log')
        axes.grid(alpha=0.3, which='both')
        axes.legend(fontsize=8)
    output.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(output, dpi=120)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument(
        '--checkpoint',
        type=Path,
        action='append',
        default=[],
        help='checkpoint to score, repeatable (default: the packaged one)',
    )
    parser.add_argument(
        '--data',
        type=Path,
        default=Path('data/procedural'),
        help='dataset root in the ModelNet40 layout',
    )
    parser.add_argument('--symmetric', choices=('AO', 'TO'), default='TO')
    parser.add_argument('--noise', action='store_true', help='Gaussian noise on the clouds')
    parser.add_argument(
        '--seen', action='store_true', help='all test categories instead of the held-out ones'
    )
    parser.add_argument('--count', type=int, default=0, help='first N pairs (0: all)')
    parser.add_argument('--max-iters', type=int, default=6)
    parser.add_argument('--batch-size', type=int, default=16)
    parser.add_argument('--threads', type=int, default=0, help='torch threads (0: default)')
    parser.add_argument('--json', type=Path, default=None, help='default: the PNG path with .json')
    parser.add_argument(
        '--output', type=Path, default=Path('runs/figures/iterations.png'), help='PNG to write'
    )
    return parser


def print_curve(
    checkpoint: Path,
    args: argparse.Namespace,
    count: int,
    seconds: float,
    rows: list[dict[str, float]],
) -> None:
    """One checkpoint's metrics per iteration count, under a line with its time per pair."""
    print(
        f'{checkpoint}: {count} pairs ({args.symmetric}, '
        f'{"noise" if args.noise else "clean"}), {args.max_iters} iterations in '
        f'{1e3 * seconds / count:.1f} ms per pair\n'
        '  iters  Error(R) mean  median  Error(t) mean  recall 1 / 5 deg'
    )
    for iters, row in enumerate(rows):
        print(
            f'  {iters:5d} {row["error_r_mean"]:14.3f} {row["error_r_median"]:7.3f} '
            f'{row["error_t_mean"]:14.4f}  {100 * row["recall_1deg"]:5.1f} / '
            f'{100 * row["recall_5deg"]:5.1f} %'
        )


def score_checkpoints(
    args: argparse.Namespace,
) -> tuple[dict[str, list[dict[str, float]]], int, int]:
    """Every checkpoint's curve on the split, printed as it comes; the curves, the pairs
    scored and the last checkpoint's test-time iteration count."""
    dataset = split_dataset(
        args.data, 'test', unseen=not args.seen, symmetric=args.symmetric, noise=args.noise
    )
    count = len(dataset) if args.count == 0 else min(args.count, len(dataset))
    loader = DataLoader(Subset(dataset, range(count)), batch_size=args.batch_size)
    checkpoints = args.checkpoint or [default_checkpoint_path()]
    curves: dict[str, list[dict[str, float]]] = {}
    default_iters = 2
    for checkpoint in checkpoints:
        model = load_model(checkpoint)
        default_iters = model.config.tfmr.iters_test
        rows, seconds = iteration_errors(model, loader, args.max_iters)
        curves[str(checkpoint)] = rows
        print_curve(checkpoint, args, count, seconds, rows)
    return curves, count, default_iters


def write_json(
    json_path: Path,
    args: argparse.Namespace,
    count: int,
    curves: dict[str, list[dict[str, float]]],
) -> None:
    """The split and every curve."""
    json_path.write_text(
        json.dumps(
            {
                'split': {
                    'symmetric': args.symmetric,
                    'noise': args.noise,
                    'seen': args.seen,
                    'count': count,
                },
                'curves': curves,
            },
            indent=2,
        )
        + '\n'
    )


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.max_iters < 1 or args.batch_size < 1 or args.count < 0:
        parser.error('--max-iters and --batch-size must be >= 1, --count >= 0')
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        curves, count, default_iters = score_checkpoints(args)
    except RopnetError as err:
        print(f'bench_iterations: error: {err}', file=sys.stderr)
        return 2
    plot(curves, default_iters, args.output)
    json_path = args.json or args.output.with_suffix('.json')
    write_json(json_path, args, count, curves)
    print(f'wrote {args.output} and {json_path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
