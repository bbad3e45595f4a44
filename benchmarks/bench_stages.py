"""What each Registrar stage buys: the same pairs registered with one stage removed at a time.

Every row is a ``Registrar`` built from the defaults with a few dotted overrides (the first row,
``all stages``, has none; ``network -> ICP`` removes every fallback; the quality-gate rows move
``refine.fallback_below_quality``, where a confident first refinement skips the stages).
Each pair of a pairs file (e.g. ``ropnet-make-pairs --random-frame`` tuning pairs) is
registered once per row, in the same process and thread count, and scored with the paper's
metrics beside the share the Registrar calls valid and the per-pair wall time (median, mean
and p95)::

    python benchmarks/bench_stages.py PAIRS.npz [--checkpoint CKPT] [--count 96] \\
        [--threads 1] [--json OUT.json]

Prints a Markdown table and the CPU's kernel level (``torch.backends.cpu``).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from ropnet_core.data.pairs import load_pairs
from ropnet_core.metrics import registration_errors
from ropnet_core.registration import Registrar
from ropnet_core.registration.config import config_from_dotted

NO_STARTS = {'starts.count': 0, 'starts.turn_candidates': 0, 'starts.tight_corr_voxels': 0.0}
NO_FEATURES = {'features.enabled': False}
NO_TURNS = {'network_turns.count': 0}
ROWS: dict[str, dict[str, object]] = {
    'all stages': {},
    'without the other starts (identity, initial)': {'refine.all_starts': False},
    'without the near / far starts': NO_STARTS,
    'without the FPFH / FGR candidate': NO_FEATURES,
    'without the turned network copies': NO_TURNS,
    'without the quality gate': {'refine.fallback_below_quality': 1.0},
    'quality gate at 0.9': {'refine.fallback_below_quality': 0.9},
    'quality gate at 0.8': {'refine.fallback_below_quality': 0.8},
    'network -> ICP (other starts kept)': {**NO_STARTS, **NO_FEATURES, **NO_TURNS},
    'network -> ICP + FPFH / FGR': {**NO_STARTS, **NO_TURNS},
    'network -> ICP + turned network copies': {**NO_STARTS, **NO_FEATURES},
}
"""Row name -> dotted ``RegistrarConfig`` overrides."""


def _cloud(points: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    return points if normals is None else np.concatenate([points, normals], axis=1)


def run_row(
    registrar: Registrar, src: list[np.ndarray], tgt: list[np.ndarray], T_gt: np.ndarray
) -> dict[str, float]:
    """Register every pair; the row's metrics."""
    T_pred, seconds, valid = [], [], []
    for source, target in zip(src, tgt, strict=True):
        start = time.perf_counter()
        result = registrar.register(source, target)
        seconds.append(time.perf_counter() - start)
        T_pred.append(result.T_target_source)
        valid.append(result.valid)
    errors = registration_errors(torch.from_numpy(np.stack(T_pred)), torch.from_numpy(T_gt))
    error_r = errors.error_r_deg.numpy()
    kept = np.array(valid)
    return {
        'error_r_mean': float(error_r.mean()),
        'error_r_median': float(np.median(error_r)),
        'error_r_max': float(error_r.max()),
        'error_t_mean': float(errors.error_t.mean()),
        'recall_2deg': float((error_r < 2.0).mean()),
        'valid': float(kept.mean()),
        'valid_within_2deg': float((error_r[kept] < 2.0).mean()) if kept.any() else float('nan'),
        'time_ms_median': 1e3 * float(np.median(seconds)),
        'time_ms_mean': 1e3 * float(np.mean(seconds)),
        'time_ms_p95': 1e3 * float(np.percentile(seconds, 95)),
    }


def markdown(rows: dict[str, dict[str, float]]) -> str:
    """The table of :func:`run_row` results."""
    lines = [
        (
            '| stages | Error(R) mean / median / max (deg) | Error(t) | < 2 deg | valid | '
            'valid and < 2 deg | ms median / mean / p95 |'
        ),
        '|---|---|---|---|---|---|---|',
    ]
    for name, r in rows.items():
        lines.append(
            f'| {name} | {r["error_r_mean"]:.2f} / {r["error_r_median"]:.2f} / '
            f'{r["error_r_max"]:.1f} | {r["error_t_mean"]:.4f} | {r["recall_2deg"]:.1%} | '
            f'{r["valid"]:.1%} | {r["valid_within_2deg"]:.1%} | '
            f'{r["time_ms_median"]:.0f} / {r["time_ms_mean"]:.0f} / {r["time_ms_p95"]:.0f} |'
        )
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('pairs', help='pairs NPZ file with T_gt')
    parser.add_argument('--checkpoint', default=None, help='default: the packaged one')
    parser.add_argument('--count', type=int, default=96, help='first N pairs (0: all)')
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--rows', default='', help='comma-separated row names (default: all)')
    parser.add_argument('--json', default=None, help='write the results here')
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    pairs = load_pairs(args.pairs)
    if pairs.T_gt is None:
        parser.error(f'{args.pairs} has no T_gt')
    count = len(pairs.src) if args.count <= 0 else min(args.count, len(pairs.src))
    src = [
        _cloud(pairs.src[i], None if pairs.src_normals is None else pairs.src_normals[i])
        for i in range(count)
    ]
    tgt = [
        _cloud(pairs.tgt[i], None if pairs.tgt_normals is None else pairs.tgt_normals[i])
        for i in range(count)
    ]
    T_gt = pairs.T_gt[:count].astype(np.float64)
    names = [n.strip() for n in args.rows.split(',') if n.strip()] or list(ROWS)
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        parser.error(f'unknown rows {unknown}; choose from {list(ROWS)}')
    model = Registrar(config_from_dotted({'network.checkpoint': args.checkpoint})).network.model
    results = {}
    for name in names:
        config = config_from_dotted({**ROWS[name], 'network.checkpoint': args.checkpoint})
        results[name] = run_row(Registrar(config, model=model), src, tgt, T_gt)
        print(f'{name}: {results[name]}', flush=True)
    print(
        f'\n{count} pairs of {args.pairs}, {args.threads} thread(s), CPU '
        f'{torch.backends.cpu.get_cpu_capability()}\n'
    )
    print(markdown(results))
    if args.json:
        with open(args.json, 'w') as handle:
            json.dump({'pairs': args.pairs, 'count': count, 'rows': results}, handle, indent=1)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
