"""Training-loss terms of ``ropnet-train`` runs, averaged over the same windows of steps.

Runs with the same ``train.seed`` draw the same batches step for step, so a short probe of a
setting (a learning rate, a loss weight) can be set against the first steps of a longer run on
those very batches, without a validation. Reads each run folder's ``train_log.csv`` and prints
one row per window and run: the mean total loss, its terms (L_init, L_fin, L_ol, L_sim) and the
mean learning rate.

    python benchmarks/loss_windows.py runs/long runs/probe --last 600
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

TERMS = ('total', 'init', 'fin', 'ol', 'sim')


class LogError(Exception):
    """A run folder without a readable ``train_log.csv``."""


def read_log(run_dir: Path) -> dict[int, dict[str, float]]:
    """``global_step -> {term: value}`` of one run (the last row of a step wins on resume)."""
    path = run_dir / 'train_log.csv'
    if not path.is_file():
        raise LogError(f'{path} does not exist')
    rows: dict[int, dict[str, float]] = {}
    with path.open(newline='') as handle:
        for row in csv.DictReader(handle):
            try:
                rows[int(row['global_step'])] = {k: float(row[k]) for k in (*TERMS, 'lr')}
            except (KeyError, ValueError) as err:
                raise LogError(f'{path}: not a ropnet-train log ({err})') from err
    return rows


def window_means(
    log: dict[int, dict[str, float]], first: int, last: int
) -> dict[str, float] | None:
    """Mean of every term over steps ``first..last`` (inclusive); None if the run has none."""
    rows = [log[s] for s in range(first, last + 1) if s in log]
    if not rows:
        return None
    return {k: sum(r[k] for r in rows) / len(rows) for k in (*TERMS, 'lr')}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('runs', nargs='+', type=Path, help='run folders of ropnet-train')
    parser.add_argument('--window', type=int, default=100, help='steps per window')
    parser.add_argument(
        '--last', type=int, default=0, help="last step shown (0: the shortest run's last step)"
    )
    args = parser.parse_args(argv)
    if args.window < 1:
        parser.error('--window must be at least 1')
    try:
        logs = [read_log(run) for run in args.runs]
    except LogError as err:
        print(f'loss_windows: {err}', file=sys.stderr)
        return 2
    if not all(logs):
        print('loss_windows: a run has no logged steps', file=sys.stderr)
        return 2
    last = args.last or min(max(log) for log in logs)
    width = max(len(str(run)) for run in args.runs)
    print(f'{"steps":>11}  {"run":{width}}  ' + '  '.join(f'{t:>6}' for t in TERMS) + '      lr')
    for first in range(1, last + 1, args.window):
        end = min(first + args.window - 1, last)
        for run, log in zip(args.runs, logs):
            means = window_means(log, first, end)
            if means is None:
                continue
            print(
                f'{first:5d}-{end:<5d}  {run!s:{width}}  '
                + '  '.join(f'{means[t]:6.3f}' for t in TERMS)
                + f'  {means["lr"]:.2e}'
            )
    return 0


if __name__ == '__main__':
    sys.exit(main())
