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


Stage = tuple[str, Callable[[], torch.Tensor | None], int]
"""(name, stage, how many times a training step runs it)."""


def build_parser() -> argparse.ArgumentParser:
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
    return parser


def build_model(parser: argparse.ArgumentParser, args: argparse.Namespace) -> ROPNet:
    """The model of ``--config`` (seeded, in training mode, compiled with ``--compile``)."""
    with open(args.config, encoding='utf-8') as handle:
        model_cfg = config_from_dict(ModelConfig, (yaml.safe_load(handle) or {}).get('model'))
    model_cfg = dataclasses.replace(
        model_cfg, tfmr=dataclasses.replace(model_cfg.tfmr, neighbour_search=args.knn_search)
    )
    torch.manual_seed(0)
    model = ROPNet(model_cfg).train()
    if args.compile and not compile_model(model, torch.device('cpu')):
        parser.error('--compile needs a C++ compiler')
    return model


def make_batch(num_points: int, batch_size: int) -> tuple[dict[str, torch.Tensor], float]:
    """A training batch of one procedural shape's pairs, and the seconds its generation took."""
    pair_cfg = PairConfig(num_points=num_points)
    rng = np.random.default_rng(0)
    points, normals = generate_shape(FAMILIES[0].name, 0)
    start = time.perf_counter()
    pairs = [make_pair(points, normals, pair_cfg, rng, train=True) for _ in range(batch_size)]
    data_s = time.perf_counter() - start
    batch = {
        'src': torch.from_numpy(np.stack([p.src for p in pairs])),
        'tgt': torch.from_numpy(np.stack([p.tgt for p in pairs])),
        'T_gt': torch.from_numpy(np.stack([p.T_gt for p in pairs])),
        'overlap_src': torch.from_numpy(np.stack([p.overlap_src for p in pairs])),
        'overlap_tgt': torch.from_numpy(np.stack([p.overlap_tgt for p in pairs])),
    }
    return batch, data_s


def attention_stage(tf: torch.nn.Module, feats_cf: torch.Tensor) -> Callable[[], torch.Tensor]:
    """The attention blocks on fixed embedded features."""

    def attention() -> torch.Tensor:
        x = tf.input_proj(feats_cf)
        outs = []
        for block in tf.blocks:
            x = block(x)
            outs.append(x)
        return torch.cat(outs, dim=1)

    return attention


def fmr_svd_stage(
    model_cfg: ModelConfig,
    src: torch.Tensor,
    tgt: torch.Tensor,
    feats: torch.Tensor,
    tgt_feats: torch.Tensor,
) -> Callable[[], torch.Tensor]:
    """Feature matching removal (similarity, top-k, gathers) and the weighted SVD."""
    n1, cfg = min(model_cfg.tfmr.top_n1, src.shape[1]), model_cfg.tfmr
    xyz = src[..., :3]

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

    return fmr_svd


def training_stages(
    model: ROPNet, batch: dict[str, torch.Tensor]
) -> tuple[list[Stage], Callable[[], torch.Tensor]]:
    """The stages of a training step on ``batch``, and the whole step (forward and loss)."""
    src, tgt = batch['src'], batch['tgt']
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
    fmr_svd = fmr_svd_stage(model.config, src, tgt, feats, tgt_feats)
    loss_fn = ROPNetLoss(config_from_dict(type(ROPNetLoss().config), {'weight_similarity': 1.0}))

    def whole() -> torch.Tensor:
        return loss_fn(model(src, tgt), batch).total

    stages = [
        ('neighbour lists (kNN + ball query)', lambda: model.neighbours(xyz), 2),
        ('point pair features', lambda: PPFEmbedding.point_pair_features(xyz, nrm, nbrs), 2),
        (
            'CG module (encoder + both decoders, both clouds)',
            lambda: sum(o.float().sum() for o in model.cg(xyz, tgt[..., :3])),
            1,
        ),
        ('PPF embedding MLP', lambda: model.transformer.embedding(xyz, nbrs, ppf), 2),
        ('attention blocks', attention_stage(tf, feats_cf), 2),
        ('FMR (similarity, top-k, gathers) + weighted SVD', fmr_svd, 1),
        ('whole training step (fwd + loss + bwd)', whole, 1),
    ]
    return stages, whole


def print_stage_times(
    args: argparse.Namespace, num_points: int, data_s: float, stages: list[Stage]
) -> float:
    """One line per stage (ms per batch); returns the time of the last one, the whole step (s)."""
    bf16 = not args.fp32
    print(
        f'batch {args.batch}, {num_points} points per cloud, '
        f'{"bf16" if bf16 else "fp32"}, threads {torch.get_num_threads()}, '
        f'knn {args.knn_search}, {"compiled" if args.compile else "eager"}; ms per batch'
    )
    print(f'{"pair generation (numpy; runs in DataLoader workers)":52s} {data_s * 1e3:8.1f}')
    step_s = 0.0
    for name, fn, times in stages:
        seconds = timed(fn, args.repeats, bf16) * times
        step_s = seconds
        print(f'{name + (f" x{times}" if times > 1 else ""):52s} {seconds * 1e3:8.1f}')
    return step_s


def print_roofline(
    whole: Callable[[], torch.Tensor], bf16: bool, batch_size: int, step_s: float
) -> None:
    """The step's matmul FLOPs (forward + backward) at the matmul peak of this run."""
    with FlopCounterMode(display=False) as counter:
        with torch.autocast('cpu', dtype=torch.bfloat16, enabled=bf16):
            loss = whole()
        loss.backward()
    flops = counter.get_total_flops()
    peak = matmul_peak(torch.bfloat16 if bf16 else torch.float32, repeats=20)
    pairs_s = batch_size / step_s
    roofline = batch_size / (flops / peak)
    print(
        f'training pairs/s {pairs_s:.1f}; step {flops / 1e9:.1f} GFLOP (fwd + bwd matmuls); '
        f'matmul peak {peak / 1e9:.0f} GFLOP/s; roofline {roofline:.1f} pairs/s '
        f'({roofline / pairs_s:.1f}x away)'
    )


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    model = build_model(parser, args)
    batch, data_s = make_batch(args.points, args.batch)
    stages, whole = training_stages(model, batch)
    step_s = print_stage_times(args, batch['src'].shape[1], data_s, stages)
    print_roofline(whole, not args.fp32, args.batch, step_s)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
