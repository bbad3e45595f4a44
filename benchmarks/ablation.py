"""Sample-efficiency ablation: each row trains for the same budget, then is evaluated on the
same held-out pairs (unseen procedural families, noise, crop 70 %, TO).

The budget is a number of optimiser steps (``--steps``; equal pairs seen) or minutes
(``--budget-min``); on a machine shared with other jobs, steps compare rows more fairly, and the
wall time of each row is reported beside it.

Rows are YAML overrides on top of a compact model (``COMPACT_MODEL``: 16 PPF neighbours, local
MLP 32-64-96, 96 attention channels); the first row is the paper's losses and optimiser.
Results go to ``RUN_ROOT/ablation.md`` and ``ablation.json``, which list every row evaluated
under ``RUN_ROOT`` so far.

    python benchmarks/ablation.py --data data/procedural --run-root runs/ablation \\
        --steps 300 --threads 1 [--rows paper,dense,...]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

COMPACT_MODEL = {
    'tfmr': {'num_neighbors': 16, 'local_channels': [32, 64, 96], 'attention_channels': 96}
}

Phases = tuple[tuple[float, list[str]], ...]
"""(fraction of the budget, extra ropnet-train arguments) per phase; phases after the first
resume the run."""
WHOLE: Phases = ((1.0, []),)

ROWS: dict[str, tuple[str, dict, Phases]] = {
    'paper': (
        "paper's losses, Adam 1e-4",
        {'loss': {'weight_similarity': 0.0}, 'train': {'lr': 1e-4, 'warmup_steps': 0}},
        WHOLE,
    ),
    'lr': (
        '+ lr 1e-3 with 200-step warm-up',
        {'loss': {'weight_similarity': 0.0}, 'train': {'lr': 1e-3, 'warmup_steps': 200}},
        WHOLE,
    ),
    'dense': (
        '+ dense similarity supervision (InfoNCE, w = 1)',
        {'loss': {'weight_similarity': 1.0}, 'train': {'lr': 1e-3, 'warmup_steps': 200}},
        WHOLE,
    ),
    'balance': (
        '+ overlap class balance (positive weight 0.5)',
        {
            'loss': {'weight_similarity': 1.0, 'overlap_pos_weight': 0.5},
            'train': {'lr': 1e-3, 'warmup_steps': 200},
        },
        WHOLE,
    ),
    'fewpts': (
        '+ fewer points early (512 sampled -> 358 after crop), then 717',
        {'loss': {'weight_similarity': 1.0}, 'train': {'lr': 1e-3, 'warmup_steps': 200}},
        ((0.5, ['--num-points', '512']), (0.5, [])),
    ),
    'curriculum': (
        '+ rotation curriculum (angles x0.25 -> x1 over 300 steps)',
        {
            'loss': {'weight_similarity': 1.0},
            'train': {
                'lr': 1e-3,
                'warmup_steps': 200,
                'rotation_curriculum_steps': 300,
                'rotation_curriculum_start': 0.25,
            },
        },
        WHOLE,
    ),
    'cgfirst': (
        '+ CG module alone for the first 150 steps',
        {
            'loss': {'weight_similarity': 1.0},
            'train': {'lr': 1e-3, 'warmup_steps': 200, 'cg_first_steps': 150},
        },
        WHOLE,
    ),
}
"""Row key -> (label, YAML overrides, phases). Rows after ``lr`` add one choice each to the
``dense`` row (the dense similarity term, lr 1e-3 with a 200-step warm-up)."""


def run(cmd: list[str], env: dict[str, str], log: Path) -> None:
    with log.open('w', encoding='utf-8') as handle:
        subprocess.run(cmd, check=True, stdout=handle, stderr=subprocess.STDOUT, env=env)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--data', required=True)
    parser.add_argument('--run-root', required=True, type=Path)
    parser.add_argument(
        '--steps',
        type=int,
        default=300,
        help='optimiser steps per row (0: no step limit, --budget-min decides)',
    )
    parser.add_argument('--budget-min', type=float, default=0.0, help='0: no time limit')
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--eval-count', type=int, default=128)
    parser.add_argument('--rows', default=','.join(ROWS))
    return parser


def train_command(
    args: argparse.Namespace,
    bindir: Path,
    run_dir: Path,
    cfg_path: Path,
    number: int,
    steps_done: int,
    fraction: float,
    extra: list[str],
) -> list[str]:
    """The ``ropnet-train`` command of phase ``number`` of a row (later phases resume)."""
    return [
        str(bindir / 'ropnet-train'),
        '--data',
        args.data,
        '--run-dir',
        str(run_dir),
        '--config',
        str(cfg_path),
        *(['--resume'] if number else []),
        *(['--max-steps', str(steps_done)] if args.steps > 0 else []),
        *(['--time-budget-min', f'{fraction * args.budget_min:g}'] if args.budget_min else []),
        '--val-pairs',
        '0',
        '--workers',
        '0',
        '--no-progress',
        '--no-tensorboard',
        '--checkpoint-every',
        '50',
        *extra,
    ]


def train_row(key: str, args: argparse.Namespace, env: dict[str, str], bindir: Path) -> Path:
    """Train one row, phase by phase, skipping the phases already done; returns its run
    folder."""
    _, overrides, phases = ROWS[key]
    run_dir = args.run_root / key
    run_dir.mkdir(parents=True, exist_ok=True)
    config = dict(overrides, model=COMPACT_MODEL)
    config['train'] = dict(config['train'], bf16=True)
    cfg_path = run_dir.parent / f'{key}.yaml'
    cfg_path.write_text(yaml.safe_dump(config), encoding='utf-8')
    steps_done = 0
    for number, (fraction, extra) in enumerate(phases):
        steps_done += round(fraction * args.steps)
        marker = run_dir / f'phase{number}.done'
        if marker.exists() or (len(phases) == 1 and (run_dir / 'last.pt').exists()):
            continue
        run(
            train_command(args, bindir, run_dir, cfg_path, number, steps_done, fraction, extra),
            env,
            run_dir.parent / f'{key}.train{number or ""}.log',
        )
        marker.touch()
    return run_dir


def evaluate_row(
    key: str, run_dir: Path, args: argparse.Namespace, env: dict[str, str], bindir: Path
) -> None:
    """Evaluate a row's last checkpoint on the held-out pairs; prints the summary."""
    summary = run_dir.parent / f'{key}.eval.json'
    run(
        [
            str(bindir / 'ropnet-eval'),
            '--checkpoint',
            str(run_dir / 'last.pt'),
            '--data',
            args.data,
            '--unseen',
            '--noise',
            '--symmetric',
            'TO',
            '--count',
            str(args.eval_count),
            '--batch-size',
            '16',
            '--json',
            str(summary),
        ],
        env,
        run_dir.parent / f'{key}.eval.log',
    )
    print(key, summary.read_text(encoding='utf-8'), flush=True)


def collect_results(run_root: Path) -> list[dict]:
    """Every row evaluated under ``run_root``, in ROWS order, with its steps and training
    minutes."""
    results = []
    for key, (label, _, _) in ROWS.items():
        summary = run_root / f'{key}.eval.json'
        if not summary.exists():
            continue
        metrics = json.loads(summary.read_text(encoding='utf-8'))
        with (run_root / key / 'train_log.csv').open(encoding='utf-8') as handle:
            rows = list(csv.DictReader(handle))
        wall_min = sum(float(r['step_time_s']) + float(r['data_time_s']) for r in rows) / 60
        results.append(
            {'row': key, 'label': label, 'steps': len(rows), 'train_min': wall_min, **metrics}
        )
    return results


def table_lines(results: list[dict], args: argparse.Namespace) -> list[str]:
    """The Markdown table of the results, under a line that states the budget."""
    budget = ' and '.join(
        part
        for part in (
            f'{args.steps} steps' if args.steps > 0 else '',
            f'{args.budget_min:g} min' if args.budget_min > 0 else '',
        )
        if part
    )
    lines = [
        (
            f'Budget {budget} per row, {args.threads} thread(s), batch 8, bf16; '
            f'{args.eval_count} held-out pairs (unseen families, noise, TO).'
        ),
        '',
        (
            '| row | steps | train min | Error(R) mean | median | Error(t) mean | recall@5° '
            '| CG OP |'
        ),
        '|---|---|---|---|---|---|---|---|',
    ]
    for r in results:
        lines.append(
            f'| {r["label"]} | {r["steps"]} | {r["train_min"]:.1f} | '
            f'{r["error_r_mean"]:.2f} | '
            f'{r["error_r_median"]:.2f} | {r["error_t_mean"]:.4f} | '
            f'{r["recall_5deg"]:.2f} | {r["overlap_precision_cg"]:.3f} |'
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.steps <= 0 and args.budget_min <= 0:
        parser.error('give a step budget (--steps) or a time budget (--budget-min)')
    unknown = sorted(set(args.rows.split(',')) - set(ROWS))
    if unknown:
        parser.error(f'unknown rows {unknown}; choose from {sorted(ROWS)}')
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    bindir = Path(sys.executable).parent
    for key in args.rows.split(','):
        run_dir = train_row(key, args, env, bindir)
        evaluate_row(key, run_dir, args, env, bindir)
    # The table holds every row evaluated under this run root, in ROWS order.
    results = collect_results(args.run_root)
    (args.run_root / 'ablation.json').write_text(json.dumps(results, indent=2), encoding='utf-8')
    lines = table_lines(results, args)
    (args.run_root / 'ablation.md').write_text('\n'.join(lines) + '\n', encoding='utf-8')
    print('\n'.join(lines))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
