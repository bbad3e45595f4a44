"""The Registrar beside Open3D's RANSAC on FPFH, pair by pair in one process.

For every pair of a pairs file (e.g. ``ropnet-make-pairs --random-frame``: unit-scale pairs of
717 points with normals) both methods register the source to the target, alternating which
goes first so that a noisy machine slows both alike. Timed without I/O:

* ours: ``Registrar.register`` on the raw arrays (preparation, network, refinement, every
  stage the configuration runs);
* the peer: Open3D RANSAC on FPFH at the protocol's unit scale — the file's normals, FPFH
  radius 0.25 with 100 neighbours, 0.05 inlier distance, 3-point samples, edge-length (0.9) and
  distance checkers, 100,000 iterations at 0.999 confidence, one thread — features included.

Prints accuracy (Error(R), Error(t)) and per-pair time (median, p95) of both, the ratio of the
medians, the thread count and the CPU's kernel level::

    OMP_NUM_THREADS=1 python benchmarks/bench_vs_ransac.py PAIRS.npz [--checkpoint CKPT] \\
        [--count 64] [--set refine.all_starts=false ...] [--json OUT.json]

Needs open3d (``pip install -e '.[benchmark]'``).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from bench_baselines import Open3DBaselines, Open3DParams
from overrides import parse_overrides

from ropnet_core.data.pairs import load_pairs
from ropnet_core.metrics import registration_errors
from ropnet_core.registration import Registrar
from ropnet_core.registration.config import config_from_dotted

PEER = Open3DParams(fpfh_radius=0.25, fpfh_max_nn=100, ransac_max_corr=0.05)
"""The peer's parameters at the unit scale of the pair protocol."""


def _summary(T_pred: list[np.ndarray], T_gt: np.ndarray, seconds: list[float]) -> dict:
    errors = registration_errors(torch.from_numpy(np.stack(T_pred)), torch.from_numpy(T_gt))
    error_r = errors.error_r_deg.numpy()
    return {
        'error_r_mean': float(error_r.mean()),
        'error_r_median': float(np.median(error_r)),
        'error_t_mean': float(errors.error_t.mean()),
        'recall_2deg': float((error_r < 2.0).mean()),
        'time_ms_median': 1e3 * float(np.median(seconds)),
        'time_ms_p95': 1e3 * float(np.percentile(seconds, 95)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('pairs', help='pairs NPZ file with T_gt and normals')
    parser.add_argument('--checkpoint', default=None, help='default: the packaged one')
    parser.add_argument('--count', type=int, default=64, help='first N pairs (0: all)')
    parser.add_argument('--threads', type=int, default=1, help='torch threads (Open3D: 1)')
    parser.add_argument('--set', action='append', default=[], metavar='NAME=VALUE')
    parser.add_argument('--json', default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    pairs = load_pairs(args.pairs)
    if pairs.T_gt is None or pairs.src_normals is None or pairs.tgt_normals is None:
        parser.error(f'{args.pairs} needs T_gt and normals')
    count = len(pairs.src) if args.count <= 0 else min(args.count, len(pairs.src))
    overrides = parse_overrides(parser, '--set', args.set, {})
    registrar = Registrar(config_from_dotted({**overrides, 'network.checkpoint': args.checkpoint}))
    peer = Open3DBaselines(PEER)
    peer.o3d.utility.set_verbosity_level(peer.o3d.utility.VerbosityLevel.Error)
    ours_T, ours_s, peer_T, peer_s = [], [], [], []
    for i in range(count):
        src = np.concatenate([pairs.src[i], pairs.src_normals[i]], axis=1)
        tgt = np.concatenate([pairs.tgt[i], pairs.tgt_normals[i]], axis=1)
        source = peer.cloud(pairs.src[i], pairs.src_normals[i])
        target = peer.cloud(pairs.tgt[i], pairs.tgt_normals[i])
        for method in ('ours', 'peer') if i % 2 == 0 else ('peer', 'ours'):
            start = time.perf_counter()
            if method == 'ours':
                ours_T.append(registrar.register(src, tgt).T_target_source)
                ours_s.append(time.perf_counter() - start)
            else:
                peer_T.append(peer.ransac_fpfh(source, target))
                peer_s.append(time.perf_counter() - start)
    T_gt = pairs.T_gt[:count].astype(np.float64)
    results = {
        'ours': _summary(ours_T, T_gt, ours_s),
        'open3d_ransac_fpfh': _summary(peer_T, T_gt, peer_s),
    }
    ratio = results['ours']['time_ms_median'] / results['open3d_ransac_fpfh']['time_ms_median']
    print(
        f'{count} pairs of {args.pairs}; torch threads {args.threads}, Open3D one thread; CPU '
        f'{torch.backends.cpu.get_cpu_capability()}'
    )
    print('| method | Error(R) mean / median | Error(t) | < 2 deg | ms median / p95 |')
    print('|---|---|---|---|---|')
    for name, r in results.items():
        print(
            f'| {name} | {r["error_r_mean"]:.2f} / {r["error_r_median"]:.2f} | '
            f'{r["error_t_mean"]:.4f} | {r["recall_2deg"]:.1%} | '
            f'{r["time_ms_median"]:.0f} / {r["time_ms_p95"]:.0f} |'
        )
    print(f'median time ratio, ours / Open3D: {ratio:.2f}')
    if args.json:
        with open(args.json, 'w') as handle:
            json.dump(
                {'pairs': args.pairs, 'count': count, 'ratio': ratio, **results}, handle, indent=1
            )
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
