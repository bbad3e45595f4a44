"""How true the Registrar's overlap scores are: ROC AUC against the true per-point overlap.

Every pair of a pairs file (``ropnet-make-pairs``, at the protocol's unit scale, with ``T_gt``)
is registered once with the default ``Registrar`` (``--set`` changes a field); a source point
truly overlaps when a target point lies within ``--threshold`` (0.05) of it under ``T_gt``.
For each pair the script keeps the network's scores (``Registration.network_overlap``), the
published ones (``Registration.overlap_score``) and, for a grid of ``overlap.aligned_weight``
and ``overlap.distance_voxels``, the scores that
:func:`ropnet_core.registration.overlap.aligned_overlap` would publish, and prints the pooled
and per-pair-mean AUC of each::

    python benchmarks/bench_overlap.py PAIRS.npz [--count 64] [--threads 1] [--json OUT]
        [--set NAME=VALUE ...]

Choose the defaults on tuning pairs; held-out pairs only report.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch
from overrides import parse_overrides

from ropnet_core.data.pairs import load_pairs, overlap_labels
from ropnet_core.metrics import overlap_roc_auc
from ropnet_core.registration import Registrar
from ropnet_core.registration.config import config_from_dotted
from ropnet_core.registration.overlap import aligned_distance
from ropnet_core.registration.scoring import ScoredPair

WEIGHTS = (0.0, 0.5, 0.8, 1.0)
SIGMAS = (1.0, 2.0, 3.0, 4.0)


def _cloud(points: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    return points if normals is None else np.concatenate([points, normals], axis=1)


def score_pairs(registrar: Registrar, pairs, count: int, threshold: float) -> dict[str, list]:
    """Register the first ``count`` pairs; per pair the truth and every score row."""
    rows: dict[str, list] = {'truth': [], 'network': [], 'published': [], 'valid': []}
    for w in WEIGHTS:
        for s in SIGMAS:
            rows[f'w={w:g} sigma={s:g}'] = []
    for i in range(count):
        src_n = None if pairs.src_normals is None else pairs.src_normals[i]
        tgt_n = None if pairs.tgt_normals is None else pairs.tgt_normals[i]
        source = registrar.prepare(_cloud(pairs.src[i], src_n))
        target = registrar.prepare(_cloud(pairs.tgt[i], tgt_n))
        result = registrar.register(source, target)
        truth = overlap_labels(pairs.src[i], pairs.tgt[i], pairs.T_gt[i], threshold)[0]
        pair = ScoredPair.of(source, target, registrar.config)
        distance = aligned_distance(pair, result.T_target_source)
        kept = source.input_to_dense >= 0
        network = result.network_overlap.astype(np.float64)
        rows['truth'].append(truth[kept])
        rows['network'].append(network[kept])
        rows['published'].append(result.overlap_score[kept].astype(np.float64))
        rows['valid'].append(result.valid)
        for w in WEIGHTS:
            for s in SIGMAS:
                geometric = np.exp(-0.5 * (distance / (s * pair.voxel_m)) ** 2)
                mixed = w * geometric[source.input_to_dense[kept]] + (1 - w) * network[kept]
                rows[f'w={w:g} sigma={s:g}'].append(mixed if result.valid else network[kept])
    return rows


def aucs(rows: dict[str, list]) -> dict[str, dict[str, float]]:
    """Pooled and per-pair-mean AUC of every score row."""
    out = {}
    for name, scores in rows.items():
        if name in ('truth', 'valid'):
            continue
        auc = overlap_roc_auc(scores, rows['truth'])
        out[name] = {'pooled': float(auc.pooled), 'mean': float(auc.pair_mean)}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('pairs', help='pairs NPZ file with T_gt (unit scale)')
    parser.add_argument('--checkpoint', default=None, help='default: the packaged one')
    parser.add_argument('--count', type=int, default=64, help='first N pairs (0: all)')
    parser.add_argument('--threshold', type=float, default=0.05, help='true-overlap distance')
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--set', action='append', default=[], metavar='NAME=VALUE')
    parser.add_argument('--json', default=None, help='write the results here')
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    pairs = load_pairs(args.pairs)
    if pairs.T_gt is None:
        parser.error(f'{args.pairs} has no T_gt')
    overrides = parse_overrides(parser, '--set', args.set)
    config = config_from_dotted({**overrides, 'network.checkpoint': args.checkpoint})
    count = len(pairs.src) if args.count <= 0 else min(args.count, len(pairs.src))
    start = time.perf_counter()
    rows = score_pairs(Registrar(config), pairs, count, args.threshold)
    results = aucs(rows)
    print(
        f'{count} pairs of {args.pairs}, {np.mean(rows["valid"]):.1%} valid, '
        f'{time.perf_counter() - start:.0f} s, CPU {torch.backends.cpu.get_cpu_capability()}'
    )
    print(f'published with {dataclasses.asdict(config.overlap)}\n')
    print('| score | AUC pooled | AUC mean over pairs |\n|---|---|---|')
    for name, auc in results.items():
        print(f'| {name} | {auc["pooled"]:.3f} | {auc["mean"]:.3f} |')
    if args.json:
        with open(args.json, 'w') as handle:
            json.dump({'pairs': args.pairs, 'count': count, 'auc': results}, handle, indent=1)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
