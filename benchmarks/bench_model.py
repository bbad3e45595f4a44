"""Speed of the network at the paper's sizes on this machine.

Prints, for one pair of 717-point clouds: forward latency (fp32 and bf16 autocast), FLOPs per pair
(``torch.utils.flop_counter``), a training step per pair (batch 8, fp32 and bf16) and the achieved
FLOP/s against the matmul peak measured in the same run.

    python benchmarks/bench_model.py [--config model.yaml] [--repeats 20] [--threads N]
"""

from __future__ import annotations

import argparse
from contextlib import nullcontext

import torch
import yaml
from timing import matmul_peak, median_seconds
from torch.utils.flop_counter import FlopCounterMode

from ropnet_core import geometry
from ropnet_core.config import ModelConfig, config_from_dict
from ropnet_core.losses import ROPNetLoss
from ropnet_core.model import ROPNet


def random_pairs(batch: int, n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random clouds with unit normals and random transforms (speed does not depend on content)."""
    gen = torch.Generator().manual_seed(seed)

    def cloud() -> torch.Tensor:
        xyz = torch.nn.functional.normalize(torch.randn(batch, n, 3, generator=gen), dim=-1)
        return torch.cat([xyz, xyz], dim=-1)

    angles = torch.rand(batch, 3, generator=gen) * 45
    T = geometry.se3_from_rt(geometry.euler_to_rotmat(angles), torch.rand(batch, 3) - 0.5)
    return {
        'src': cloud(),
        'tgt': cloud(),
        'T_gt': T,
        'overlap_src': torch.rand(batch, n, generator=gen) > 0.3,
        'overlap_tgt': torch.rand(batch, n, generator=gen) > 0.3,
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        '--config',
        help='YAML with a ModelConfig, or a training YAML with a '
        'model section (default: the paper sizes)',
    )
    parser.add_argument('--points', type=int, default=717)
    parser.add_argument('--batch', type=int, default=8, help='training batch size')
    parser.add_argument('--repeats', type=int, default=10)
    parser.add_argument('--threads', type=int, default=0, help='torch threads (0: default)')
    return parser


def model_config(path: str | None) -> ModelConfig:
    """The ModelConfig of ``path`` (the paper sizes without one)."""
    config = ModelConfig()
    if path:
        with open(path, encoding='utf-8') as handle:
            data = yaml.safe_load(handle) or {}
        # A training YAML (config/train.yaml) holds the model under 'model'.
        config = config_from_dict(ModelConfig, data.get('model', data))
    return config


def count_flops(
    model: ROPNet,
    loss_fn: ROPNetLoss,
    one: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
) -> tuple[float, float]:
    """FLOPs of a forward pass of ``one`` and of a training step per pair of ``batch``."""
    model.eval()
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(one['src'], one['tgt'])
    flops_fwd = counter.get_total_flops()
    model.train()
    with FlopCounterMode(display=False) as counter:
        loss_fn(model(batch['src'], batch['tgt']), batch).total.backward()
    flops_train = counter.get_total_flops() / len(batch['src'])
    return flops_fwd, flops_train


def print_setup(
    model: ROPNet, points: int, peaks: dict[str, float], flops_fwd: float, flops_train: float
) -> None:
    print(
        f'threads: {torch.get_num_threads()}  points: {points}  '
        f'params: {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M'
    )
    print(
        f'matmul peak: fp32 {peaks["fp32"] / 1e9:.0f} GFLOP/s, '
        f'bf16 {peaks["bf16"] / 1e9:.0f} GFLOP/s'
    )
    print(
        f'FLOPs per pair: forward (2 TFMR iterations) {flops_fwd / 1e9:.2f} G, '
        f'training step (1 iteration, fwd+bwd) {flops_train / 1e9:.2f} G'
    )


def time_precision(
    bf16: bool,
    model: ROPNet,
    loss_fn: ROPNetLoss,
    optimiser: torch.optim.Optimizer,
    one: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    repeats: int,
) -> tuple[float, float]:
    """Median seconds of a forward pass of ``one`` and of a training step on ``batch``, in
    fp32 or under bf16 autocast."""

    def autocast() -> torch.autocast | nullcontext[None]:
        return torch.autocast('cpu', dtype=torch.bfloat16) if bf16 else nullcontext()

    def forward() -> None:
        with torch.inference_mode(), autocast():
            model(one['src'], one['tgt'])

    def train_step() -> None:
        with autocast():
            terms = loss_fn(model(batch['src'], batch['tgt']), batch)
        optimiser.zero_grad()
        terms.total.backward()
        optimiser.step()

    model.eval()
    fwd = median_seconds(forward, repeats, warmup=2)
    model.train()
    step = median_seconds(train_step, max(3, repeats // 3), warmup=1)
    return fwd, step


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    config = model_config(args.config)
    torch.manual_seed(0)
    model = ROPNet(config)
    loss_fn = ROPNetLoss()
    one = random_pairs(1, args.points)
    batch = random_pairs(args.batch, args.points)
    flops_fwd, flops_train = count_flops(model, loss_fn, one, batch)
    peaks = {'fp32': matmul_peak(torch.float32), 'bf16': matmul_peak(torch.bfloat16)}
    print_setup(model, args.points, peaks, flops_fwd, flops_train)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    for name in ('fp32', 'bf16'):
        fwd, step = time_precision(
            name == 'bf16', model, loss_fn, optimiser, one, batch, args.repeats
        )
        print(
            f'{name}: forward {fwd * 1e3:7.1f} ms/pair ({flops_fwd / fwd / 1e9:6.1f} GFLOP/s, '
            f'{100 * flops_fwd / fwd / peaks[name]:4.1f} % of peak) | training step '
            f'{step / args.batch * 1e3:7.1f} ms/pair = {args.batch / step:5.2f} pairs/s '
            f'({100 * flops_train * args.batch / step / peaks[name]:4.1f} % of peak)'
        )
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
