"""Network alone vs network + refinement through the Registrar, on a pairs file.

The pairs (e.g. held-out procedural families, noise, crop 70 %) go through the same
``Registrar`` a user calls, once with ``refine=False`` and once with the default refinement, and
are scored with the paper's metrics over all pairs; beside them the fraction of registrations
the Registrar calls valid, the mean Error(R) over those, the fraction where an extra ICP
start or the feature candidate won (``restarted``) and where the feature candidate won
(``RegistrarConfig.features``).

    ropnet-make-pairs --dataset data/procedural --partition test --categories unseen_test \\
        --symmetric TO --noise --count 256 --output pairs_unseen_noise_TO.npz
    python benchmarks/bench_refine_pairs.py pairs_unseen_noise_TO.npz [--checkpoint CKPT]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from overrides import parse_overrides

from ropnet_core.data.pairs import PairsFile, load_pairs
from ropnet_core.metrics import registration_errors, summarise
from ropnet_core.registration import Registrar
from ropnet_core.registration.config import config_from_dotted


@dataclass
class Outcomes:
    """What the Registrar returned for each pair of one run, in pair order."""

    T_pred: list[np.ndarray] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    """Seconds of each ``register`` call."""
    valid: list[bool] = field(default_factory=list)
    restarted: list[bool] = field(default_factory=list)
    fitness: list[float] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)
    candidates: list[str] = field(default_factory=list)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('pairs')
    parser.add_argument('--checkpoint', default=None, help='default: the packaged one')
    parser.add_argument('--count', type=int, default=0, help='first N pairs (0: all)')
    parser.add_argument('--threads', type=int, default=0)
    parser.add_argument('--json', default=None)
    parser.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='NAME=VALUE',
        help='a RegistrarConfig field for both runs, dotted (refine.max_iters=20; YAML value), '
        'repeatable',
    )
    parser.add_argument(
        '--refined-only',
        action='store_true',
        help='skip the network-alone run (e.g. when tuning refinement)',
    )
    parser.add_argument(
        '--per-pair',
        action='store_true',
        help="also write every pair's errors, fitness and validity to --json",
    )
    return parser


def pair_clouds(pairs: PairsFile, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Source and target of pair ``i``, with their normals as extra columns where the file has
    them."""
    src = (
        pairs.src[i]
        if pairs.src_normals is None
        else np.concatenate([pairs.src[i], pairs.src_normals[i]], axis=1)
    )
    tgt = (
        pairs.tgt[i]
        if pairs.tgt_normals is None
        else np.concatenate([pairs.tgt[i], pairs.tgt_normals[i]], axis=1)
    )
    return src, tgt


def register_pairs(registrar: Registrar, pairs: PairsFile, count: int) -> Outcomes:
    """The first ``count`` pairs through ``registrar``, each timed."""
    outcomes = Outcomes()
    for i in range(count):
        src, tgt = pair_clouds(pairs, i)
        start = time.perf_counter()
        result = registrar.register(src, tgt)
        outcomes.times.append(time.perf_counter() - start)
        outcomes.T_pred.append(result.T_target_source)
        outcomes.valid.append(result.valid)
        outcomes.restarted.append(result.restarted)
        outcomes.fitness.append(result.fitness)
        outcomes.reasons.append(result.reason)
        outcomes.candidates.append(result.candidate)
    return outcomes


def method_result(
    outcomes: Outcomes, T_gt: np.ndarray, per_pair: bool
) -> dict[str, float | dict[str, list]]:
    """The paper's metrics of one run over all pairs, with validity, restarts and feature
    candidates; every pair's figures too with ``per_pair``."""
    errors = registration_errors(
        torch.from_numpy(np.stack(outcomes.T_pred)),
        torch.from_numpy(T_gt.astype(np.float64)),
    )
    kept = np.array(outcomes.valid)
    result = {
        **summarise(errors),
        'time_s_median': float(np.median(outcomes.times)),
        'valid_fraction': float(kept.mean()),
        'restarted_fraction': float(np.mean(outcomes.restarted)),
        'features_fraction': float(np.mean(np.array(outcomes.candidates) == 'features')),
        'valid_error_r_mean': float(errors.error_r_deg[kept].mean())
        if kept.any()
        else float('nan'),
    }
    if per_pair:
        result['per_pair'] = {
            'error_r_deg': errors.error_r_deg.tolist(),
            'error_t': errors.error_t.tolist(),
            'fitness': outcomes.fitness,
            'valid': outcomes.valid,
            'reason': outcomes.reasons,
            'restarted': outcomes.restarted,
            'candidate': outcomes.candidates,
        }
    return result


def print_results(count: int, pairs_path: str, results: dict[str, dict]) -> None:
    """One line per run under a header."""
    print(f'{count} pairs from {pairs_path}')
    print(
        f'{"method":22s} {"Error(R) mean":>13s} {"median":>7s} {"Error(t) mean":>13s} '
        f'{"median":>7s} {"rec@1°":>6s} {"rec@5°":>6s} {"ms/pair":>8s} {"valid":>6s} '
        f'{"valid mean":>10s} {"restarted":>9s} {"features":>8s}'
    )
    for name, r in results.items():
        print(
            f'{name:22s} {r["error_r_mean"]:13.3f} {r["error_r_median"]:7.3f} '
            f'{r["error_t_mean"]:13.4f} {r["error_t_median"]:7.4f} {r["recall_1deg"]:6.2f} '
            f'{r["recall_5deg"]:6.2f} {r["time_s_median"] * 1e3:8.1f} '
            f'{r["valid_fraction"]:6.2f} {r["valid_error_r_mean"]:10.3f} '
            f'{r["restarted_fraction"]:9.2f} {r["features_fraction"]:8.2f}'
        )


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    pairs = load_pairs(args.pairs)
    count = len(pairs.src) if args.count <= 0 else min(args.count, len(pairs.src))
    if pairs.T_gt is None:
        parser.error(f'{args.pairs} has no T_gt')
    overrides = parse_overrides(
        parser,
        '--set',
        args.set,
        {'refine.enabled': 'see --refined-only', 'network.checkpoint': 'see --checkpoint'},
    )
    results = {}
    for refine in (True,) if args.refined_only else (False, True):
        registrar = Registrar(
            config_from_dotted(
                {**overrides, 'network.checkpoint': args.checkpoint, 'refine.enabled': refine}
            )
        )
        outcomes = register_pairs(registrar, pairs, count)
        name = 'network + refinement' if refine else 'network alone'
        results[name] = method_result(outcomes, pairs.T_gt[:count], args.per_pair)
    print_results(count, args.pairs, results)
    if args.json:
        with open(args.json, 'w', encoding='utf-8') as handle:
            json.dump(results, handle, indent=2)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
