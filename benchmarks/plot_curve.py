"""Learning curve of one or more ``ropnet-train`` runs: validation accuracy against training time.

Reads each run folder's ``train_log.csv`` (per-step times) and ``val_log.csv`` (per-epoch
validation) and draws validation Error(R) mean and median and the CG head's overlap precision
against the minutes spent in training steps (validation and checkpoint writing excluded), with
the 60-minute from-scratch targets as dashed lines. A run trained with ``train.ema_decay`` gets a
second curve, ``(moving average)``, from the ``ema_*`` columns. Also prints the points as a table.

    python benchmarks/plot_curve.py runs/scratch3 --output runs/figures/curve.png
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import dataclass
from pathlib import Path

TARGETS = {'error_r_mean': 5.0, 'error_r_median': 3.0, 'overlap_precision_cg': 0.8}
"""From-scratch targets at 60 minutes: mean and median Error(R) (deg), CG precision."""


@dataclass(frozen=True)
class CurvePoint:
    """One validation of a run.

    Attributes:
        minutes: training-step time spent up to this validation (min).
        global_step: optimiser steps taken.
        error_r_mean, error_r_median: validation Error(R) (deg).
        overlap_precision_cg: the CG head's overlap precision at d = 0.05.
    """

    minutes: float
    global_step: int
    error_r_mean: float
    error_r_median: float
    overlap_precision_cg: float


def read_rows(path: Path) -> list[dict[str, str]]:
    """Rows of a CSV log; exits with a message when it is missing."""
    if not path.is_file():
        sys.exit(f'plot_curve: {path} does not exist (is {path.parent} a ropnet-train run?)')
    with path.open(newline='') as handle:
        return list(csv.DictReader(handle))


def curve(run_dir: Path, prefix: str = '') -> list[CurvePoint]:
    """The validation points of ``run_dir``, in training order; ``prefix='ema_'`` reads those
    of the moving average of the weights (none when the run kept no average)."""
    steps = read_rows(run_dir / 'train_log.csv')
    elapsed: dict[int, float] = {}
    total = 0.0
    for row in steps:
        total += float(row['step_time_s'])
        elapsed[int(row['global_step'])] = total / 60.0
    points = []
    for row in read_rows(run_dir / 'val_log.csv'):
        step = int(row['global_step'])
        if step not in elapsed or not row.get(f'{prefix}error_r_mean'):
            continue
        points.append(
            CurvePoint(
                elapsed[step],
                step,
                float(row[f'{prefix}error_r_mean']),
                float(row[f'{prefix}error_r_median']),
                float(row[f'{prefix}overlap_precision_cg']),
            )
        )
    return points


def plot(curves: dict[str, list[CurvePoint]], output: Path) -> None:
    """Two panels: Error(R) (mean solid, median dashed) and CG precision, per run."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(10, 4), layout='constrained')
    FigureCanvasAgg(figure)
    error_axes, precision_axes = figure.subplots(1, 2)
    for index, (label, points) in enumerate(curves.items()):
        minutes = [p.minutes for p in points]
        colour = f'C{index}'
        error_axes.plot(
            minutes,
            [p.error_r_mean for p in points],
            '-o',
            color=colour,
            ms=3,
            label=f'{label} mean',
        )
        error_axes.plot(
            minutes,
            [p.error_r_median for p in points],
            '--s',
            color=colour,
            ms=3,
            label=f'{label} median',
        )
        precision_axes.plot(
            minutes,
            [p.overlap_precision_cg for p in points],
            '-o',
            color=colour,
            ms=3,
            label=label,
        )
    for name, axes in (
        ('error_r_mean', error_axes),
        ('error_r_median', error_axes),
        ('overlap_precision_cg', precision_axes),
    ):
        axes.axhline(TARGETS[name], color='grey', ls=':', lw=1)
    error_axes.set(
        xlabel='training minutes (steps only)',
        ylabel='validation Error(R) (deg)',
        title='rotation error (targets at 60 min: 5 / 3 deg)',
    )
    precision_axes.set(
        xlabel='training minutes (steps only)',
        ylabel='precision at d = 0.05',
        title='CG overlap precision (target 0.8)',
    )
    for axes in (error_axes, precision_axes):
        axes.axvline(60.0, color='grey', ls=':', lw=1)
        axes.grid(alpha=0.3)
        axes.legend(fontsize=8)
    output.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(output, dpi=120)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('runs', type=Path, nargs='+', help='ropnet-train run folders')
    parser.add_argument(
        '--output', type=Path, default=Path('runs/figures/curve.png'), help='PNG to write'
    )
    args = parser.parse_args(argv)
    curves: dict[str, list[CurvePoint]] = {}
    for run in args.runs:
        curves[str(run)] = curve(run)
        if average := curve(run, prefix='ema_'):
            curves[f'{run} (moving average)'] = average
    for label, points in curves.items():
        print(f'{label}:\n  minutes   step   Error(R) mean  median   CG precision')
        for p in points:
            print(
                f'  {p.minutes:7.1f} {p.global_step:6d} {p.error_r_mean:14.2f} '
                f'{p.error_r_median:7.2f} {p.overlap_precision_cg:14.3f}'
            )
    if not any(curves.values()):
        sys.exit('plot_curve: no validation rows to plot')
    plot(curves, args.output)
    print(f'wrote {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
