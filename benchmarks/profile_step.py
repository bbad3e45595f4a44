"""Where a training step's time goes, stage by stage (forward + backward of each stage alone).

Stages: data generation (pair protocol, per pair), neighbour lists (kNN + ball query), PPFs,
CG module (encoder + decoders), PPF embedding MLP, attention blocks, feature matching removal
(similarity, top-k, gathers) and weighted SVD, plus the whole step for reference.

The last line gives the step's matmul FLOPs, the matmul peak measured in the same run and the
roofline throughput.

    python benchmarks/profile_step.py [--config config/train.yaml] [--points 1024]
        [--knn-search matmul] [--compile] [--fp32]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
import yaml
from timing import matmul_peak
from torch.utils.flop_counter import FlopCounterMode

from ropnet_core import geometry
from ropnet_core.config import ModelConfig, PairConfig, config_from_dict
from ropnet_core.data.pairs import make_pair
from ropnet_core.data.procedural import FAMILIES, generate_shape
from ropnet_core.losses import ROPNetLoss
from ropnet_core.model import PPFEmbedding, ROPNet
from ropnet_core.training import compile_model


def timed(fn: Callable[[], torch.Tensor | None], repeats: int, bf16: bool) -> float:
    """Median seconds of ``fn`` (forward under autocast, then backward of its sum if any)."""
    times = []
    for i in range(repeats + 1):
        start = time.perf_counter()
        with torch.autocast('cpu', dtype=torch.bfloat16, enabled=bf16):
            out = fn()
        if out is not None and out.requires_grad:
            out.float().sum().backward()
        if i:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--config', default='config/train.yaml')
    parser.add_argument('--points', type=int, default=1024, help='points before the crop')
    parser.add_argument('--batch', type=int, default=8)
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--fp32', action='store_true', help='no bf16 autocast')
    parser.add_argument(
        '--knn-search',
        choices=('auto', 'kdtree', 'matmul'),
        default='auto',
        help='neighbour search (matmul: the search before the k-d tree)',
    )
    parser.add_argument(
        '--compile',
        action='store_true',
        help='torch.compile the CG module and the transformer as ropnet-train '
        'does (affects the CG and whole-step lines; the embedding and '
        'attention lines call submodules and stay eager)',
    )
    args = parser.parse_args(argv)
    with open(args.config, encoding='utf-8') as handle:
        model_cfg = config_from_dict(ModelConfig, (yaml.safe_load(handle) or {}).get('model'))
    model_cfg = dataclasses.replace(
        model_cfg, tfmr=dataclasses.replace(model_cfg.tfmr, neighbour_search=args.knn_search)
    )
    bf16 = not args.fp32
    torch.manual_seed(0)
    model = ROPNet(model_cfg).train()
    if args.compile and not compile_model(model, torch.device('cpu')):
        parser.error('--compile needs a C++ compiler')
    pair_cfg = PairConfig(num_points=args.points)
    rng = np.random.default_rng(0)
    points, normals = generate_shape(FAMILIES[0].name, 0)

    start = time.perf_counter()
    pairs = [make_pair(points, normals, pair_cfg, rng, train=True) for _ in range(args.batch)]
    data_s = time.perf_counter() - start
    src = torch.from_numpy(np.stack([p.src for p in pairs]))
    tgt = torch.from_numpy(np.stack([p.tgt for p in pairs]))
    batch = {
        'src': src,
        'tgt': tgt,
        'T_gt': torch.from_numpy(np.stack([p.T_gt for p in pairs])),
        'overlap_src': torch.from_numpy(np.stack([p.overlap_src for p in pairs])),
        'overlap_tgt': torch.from_numpy(np.stack([p.overlap_tgt for p in pairs])),
    }
    xyz, nrm = src[..., :3], src[..., 3:]
    nbrs = model.neighbours(xyz)
    ppf = PPFEmbedding.point_pair_features(xyz, nrm, nbrs)
    feats_cf = model.transformer.embedding(xyz, nbrs, ppf).detach()
    tf = model.transformer
    feats = tf(xyz, nbrs, ppf).detach().requires_grad_()
    tgt_feats = tf(
        tgt[..., :3],
        model.neighbours(tgt[..., :3]),
        PPFEmbedding.point_pair_features(
            tgt[..., :3], tgt[..., 3:], model.neighbours(tgt[..., :3])
        ),
    ).detach()
    n1, cfg = min(model_cfg.tfmr.top_n1, src.shape[1]), model_cfg.tfmr

    def attention() -> torch.Tensor:
        x = tf.input_proj(feats_cf)
        outs = []
        for block in tf.blocks:
            x = block(x)
            outs.append(x)
        return torch.cat(outs, dim=1)

    def fmr_svd() -> torch.Tensor:
        idx1 = torch.arange(n1).expand(src.shape[0], -1)
        sim = geometry.gather_points(feats, idx1) @ tgt_feats.transpose(1, 2)
        keep = sim.detach().max(-1).values.topk(round(cfg.top_prob_train * n1), dim=1).indices
        sim2 = torch.gather(sim, 1, keep[..., None].expand(-1, -1, sim.shape[-1]))
        w, cols = sim2.topk(cfg.top_k_train, dim=-1)
        w = w.float().clamp_min(1e-6)
        w = w / w.sum(-1, keepdim=True)
        matched = (geometry.gather_points(tgt[..., :3], cols) * w[..., None]).sum(2)
        rot, _ = geometry.weighted_kabsch(geometry.gather_points(xyz, keep), matched, None)
        return rot

    loss_fn = ROPNetLoss(config_from_dict(type(ROPNetLoss().config), {'weight_similarity': 1.0}))

    def whole() -> torch.Tensor:
        return loss_fn(model(src, tgt), batch).total

    # (name, stage, how many times a training step runs it)
    stages = [
        ('neighbour lists (kNN + ball query)', lambda: model.neighbours(xyz), 2),
        ('point pair features', lambda: PPFEmbedding.point_pair_features(xyz, nrm, nbrs), 2),
        (
            'CG module (encoder + both decoders, both clouds)',
            lambda: sum(o.float().sum() for o in model.cg(xyz, tgt[..., :3])),
            1,
        ),
        ('PPF embedding MLP', lambda: model.transformer.embedding(xyz, nbrs, ppf), 2),
        ('attention blocks', attention, 2),
        ('FMR (similarity, top-k, gathers) + weighted SVD', fmr_svd, 1),
        ('whole training step (fwd + loss + bwd)', whole, 1),
    ]
    print(
        f'batch {args.batch}, {src.shape[1]} points per cloud, '
        f'{"bf16" if bf16 else "fp32"}, threads {torch.get_num_threads()}, '
        f'knn {args.knn_search}, {"compiled" if args.compile else "eager"}; ms per batch'
    )
    print(f'{"pair generation (numpy; runs in DataLoader workers)":52s} {data_s * 1e3:8.1f}')
    step_s = 0.0
    for name, fn, times in stages:
        seconds = timed(fn, args.repeats, bf16) * times
        step_s = seconds
        print(f'{name + (f" x{times}" if times > 1 else ""):52s} {seconds * 1e3:8.1f}')

    # Roofline: the step's matmul FLOPs (forward + backward) at the matmul peak of this run.
    with FlopCounterMode(display=False) as counter:
        with torch.autocast('cpu', dtype=torch.bfloat16, enabled=bf16):
            loss = whole()
        loss.backward()
    flops = counter.get_total_flops()
    peak = matmul_peak(torch.bfloat16 if bf16 else torch.float32, repeats=20)
    pairs_s = args.batch / step_s
    roofline = args.batch / (flops / peak)
    print(
        f'training pairs/s {pairs_s:.1f}; step {flops / 1e9:.1f} GFLOP (fwd + bwd matmuls); '
        f'matmul peak {peak / 1e9:.0f} GFLOP/s; roofline {roofline:.1f} pairs/s '
        f'({roofline / pairs_s:.1f}x away)'
    )
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
