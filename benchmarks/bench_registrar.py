"""Speed and accuracy of the scan registrar (``ropnet_core.registration.Registrar``).

Prints, for this machine and the default ``RegistrarConfig``:

* the matmul peak (fp32 and bf16, square 1024 matmul) measured in the same run;
* per-stage medians: preprocessing of a 100k-point LiDAR frame (clean, voxel, normals, sample),
  the network per pair in fp32 and bf16 with its FLOPs (``FlopCounterMode``) and achieved
  FLOP/s (and in bf16, call by call in turn, the network with fp32 weights that autocast casts
  on every call against the Registrar's copy with bf16 weights), the refinement per pair, and
  the feature candidate of a LiDAR pair and the network on turned copies of its source (which
  the refinement computes only where a pair fits poorly);
* accuracy on three benchmarks, a depth camera on a turntable and a LiDAR in a street (simulated
  by ``ropnet_ros.scenes``) and the Stanford bunny range scans (real,
  ``bench_bunny.DEFAULT_DATA``), for the network alone, the network + ICP, and ICP from identity;
  and how far bf16 moves the network's estimate from fp32.

Without a checkpoint the network has random weights: its speed is real, its accuracy is not.

    python benchmarks/bench_registrar.py [--checkpoint PATH] [--repeats 15] [--threads N]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from bench_bunny import DEFAULT_DATA as BUNNY
from bench_bunny import errors, read_poses, world_pose
from timing import matmul_peak
from torch.utils.flop_counter import FlopCounterMode

from ropnet_core.checkpoint import load_model
from ropnet_core.config import ModelConfig
from ropnet_core.errors import CheckpointError
from ropnet_core.io import read_ply
from ropnet_core.model import ROPNet, compile_network
from ropnet_core.preprocess import PreparedCloud
from ropnet_core.refine import point_to_plane_icp
from ropnet_core.registration import Registrar, RegistrarConfig, Registration
from ropnet_core.registration.config import replace_dotted
from ropnet_core.registration.features import feature_estimates
from ropnet_ros.scenes import DepthCamera, SpinningLidar, scan, street_scenario, turntable_scenario

BUNNY_PAIRS = (
    ('bun045', 'bun000'),
    ('bun090', 'bun045'),
    ('bun000', 'bun315'),
    ('bun315', 'bun270'),
)
"""(source, target) scans about 45 degrees apart."""

Pair = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(source (N, 3), target (M, 3), T_target_source (4, 4))."""


# ------------------------------------------------------------------------------------------
# Benchmark data


def scenario_pairs(
    scenario, gaps_s: tuple[float, ...], starts_s: tuple[float, ...], seed: int = 0
) -> list[Pair]:
    """Frames ``gap`` apart: the later frame is the source, the earlier one the target."""
    rng = np.random.default_rng(seed)
    pairs = []
    for start in starts_s:
        T_world_target = scenario.pose_at(start)
        target = scan(scenario.scene, scenario.sensor, T_world_target, rng)
        for gap in gaps_s:
            T_world_source = scenario.pose_at(start + gap)
            source = scan(scenario.scene, scenario.sensor, T_world_source, rng)
            pairs.append((source, target, np.linalg.inv(T_world_target) @ T_world_source))
    return pairs


def bunny_pairs() -> list[Pair]:
    """Stanford bunny scans about 45 degrees apart, with bench_bunny's reading of bun.conf."""
    poses = {name: world_pose(*pose) for name, pose in read_poses(BUNNY / 'bun.conf').items()}
    clouds = {
        name: read_ply(BUNNY / f'{name}.ply').points for pair in BUNNY_PAIRS for name in pair
    }
    return [(clouds[s], clouds[t], np.linalg.inv(poses[t]) @ poses[s]) for s, t in BUNNY_PAIRS]


def benchmarks() -> dict[str, tuple[list[Pair], dict]]:
    """name -> (pairs, RegistrarConfig overrides by dotted name)."""
    turntable = turntable_scenario(0, sensor=DepthCamera(width=320, height=240))
    street = street_scenario(0)
    out = {
        'turntable depth 3deg': (scenario_pairs(turntable, (0.1,), (0.0, 2.0, 4.0, 6.0)), {}),
        'turntable depth 15deg': (scenario_pairs(turntable, (0.5,), (0.0, 2.0, 4.0, 6.0)), {}),
        'street lidar 0.3m': (scenario_pairs(street, (0.1,), (0.0, 2.5, 5.0, 7.5)), {}),
        'street lidar 1.5m': (scenario_pairs(street, (0.5,), (0.0, 2.5, 5.0, 7.5)), {}),
    }
    if BUNNY.is_dir():
        out['bunny scans 45deg'] = (bunny_pairs(), {'preparation.orient_normals': 'outward'})
    return out


# ------------------------------------------------------------------------------------------
# Stages


def load_network(checkpoint: str | None) -> tuple[ROPNet, str]:
    try:
        return load_model(checkpoint), f'checkpoint {checkpoint or "(packaged default)"}'
    except CheckpointError as err:
        torch.manual_seed(0)
        return ROPNet(ModelConfig()).eval(), f'RANDOM WEIGHTS ({err})'


def bench_preprocess(registrar: Registrar, frame: np.ndarray, repeats: int) -> None:
    stages: dict[str, list[float]] = {}
    prepared = registrar.prepare(frame)
    for _ in range(repeats):
        prepared = registrar.prepare(frame)
        for name, value in prepared.timings_s.items():
            stages.setdefault(name, []).append(value)
    med = {name: 1e3 * statistics.median(values) for name, values in stages.items()}
    parts = ', '.join(
        f'{name} {med[name]:.1f}' for name in ('clean', 'voxel', 'normals', 'sample')
    )
    print(
        f'  {frame.shape[0]} points -> {prepared.num_dense} dense '
        f'(voxel {prepared.voxel_size_m:.3g} m), sample {prepared.sample_idx.shape[0]}: '
        f'total {med["total"]:.1f} ms [{parts}]  (budget 30 ms: '
        f'{"ok" if med["total"] <= 30 else "OVER"})'
    )


def bench_network(
    model: ROPNet,
    base: RegistrarConfig,
    src: PreparedCloud,
    tgt: PreparedCloud,
    repeats: int,
    peaks: dict[str, float],
    compile_model: bool = False,
) -> None:
    probe = Registrar(base, model=model)
    src_t, tgt_t, _, _ = probe.network.pair_input(src, tgt)
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        # What the Registrar runs: the target's overlap decoder is skipped.
        model(src_t, tgt_t, num_iters=base.network.num_iters, target_overlap=False)
    flops = counter.get_total_flops()
    print(f'  FLOPs per pair ({src_t.shape[1]} + {tgt_t.shape[1]} points): {flops / 1e9:.2f} G')
    # Only now: a first compiled call under the FLOP counter's dispatch mode leaves the modules
    # running eagerly.
    if compile_model and not compile_network(model, probe.device):
        print('  no C++ compiler: the timings below are eager')
    for name, bf16 in (('fp32', False), ('bf16', True)):
        config = replace_dotted(base, {'network.bf16': bf16, 'refine.enabled': False})
        registrar = Registrar(config, model=model)
        times = []
        start = time.perf_counter()
        registrar.register(src, tgt)
        print(f'  {name}: first pair {time.perf_counter() - start:.1f} s (compilation, if any)')
        for _ in range(repeats):
            times.append(registrar.register(src, tgt).timings_s['network'])
        seconds = statistics.median(times)
        print(
            f'  {name}: {seconds * 1e3:8.1f} ms/pair, {flops / seconds / 1e9:6.1f} GFLOP/s '
            f'= {100 * flops / seconds / peaks[name]:5.1f} % of the {name} matmul peak  '
            f'(budget 50 ms: {"ok" if seconds <= 0.05 else "OVER"})'
        )
    if not compile_model:
        bench_bf16_weights(model, registrar, src_t, tgt_t, repeats)


def bench_bf16_weights(
    model: ROPNet, registrar: Registrar, src_t: torch.Tensor, tgt_t: torch.Tensor, repeats: int
) -> None:
    """The bf16 network with fp32 weights (autocast casts them on every call) against the
    Registrar's copy with bf16 linear weights, call by call in turn, so that a machine whose
    speed drifts affects both alike."""
    times: dict[str, list[float]] = {'fp32 weights': [], 'bf16 weights': []}
    outputs = {}
    for _ in range(2 * repeats):
        for name, network in (('fp32 weights', model), ('bf16 weights', registrar.model)):
            start = time.perf_counter()
            with (
                torch.inference_mode(),
                torch.autocast(registrar.device.type, dtype=torch.bfloat16),
            ):
                outputs[name] = network(
                    src_t,
                    tgt_t,
                    num_iters=registrar.config.network.num_iters,
                    target_overlap=False,
                ).T_target_source
            times[name].append(time.perf_counter() - start)
    same = torch.equal(outputs['fp32 weights'], outputs['bf16 weights'])
    print(
        '  bf16, interleaved: '
        + ', '.join(
            f'{name} {1e3 * statistics.median(values):.1f} ms' for name, values in times.items()
        )
        + f' (the Registrar runs the latter; same estimate: {"yes" if same else "NO"})'
    )


def seconds(call: Callable[..., object], *args: object) -> float:
    """Wall time of one ``call(*args)`` (s)."""
    start = time.perf_counter()
    call(*args)
    return time.perf_counter() - start


def bench_features(
    registrar: Registrar, src: PreparedCloud, tgt: PreparedCloud, repeats: int
) -> None:
    """The feature candidate of a pair (run where a pair fits poorly): FPFH of both clouds,
    matching and FGR; and with the target's descriptors already computed, as in a sequence."""
    fresh, cached = [], []
    for _ in range(repeats):
        src_c, tgt_c = dataclasses.replace(src), dataclasses.replace(tgt)
        fresh.append(seconds(feature_estimates, src_c, tgt_c, registrar.config))
        cached.append(
            seconds(feature_estimates, dataclasses.replace(src), tgt_c, registrar.config)
        )
    print(
        f'  {src.num_dense} + {tgt.num_dense} dense points: '
        f'{1e3 * statistics.median(fresh):.1f} ms, '
        f"{1e3 * statistics.median(cached):.1f} ms with the target's descriptors cached"
    )


def bench_network_turns(
    registrar: Registrar, src: PreparedCloud, tgt: PreparedCloud, repeats: int
) -> None:
    """The network's estimates for ``network_turns.count`` turned copies of the source in one
    batch (``Network.turn_estimates``), against one pass on the pair as it is."""
    turns, angle = registrar.config.network_turns.count, registrar.config.network_turns.angle_deg
    if not turns:
        print('  off (network_turns.count = 0)')
        return
    network = registrar.network
    network_input = network.pair_input(src, tgt)[:2]
    single, batch = [], []
    for _ in range(repeats):
        single.append(seconds(network.forward, *network_input))
        batch.append(seconds(network.turn_estimates, src, tgt, turns, angle))
    print(
        f'  {turns} copies turned {angle:g} deg: '
        f'{1e3 * statistics.median(batch):.1f} ms per batch, against '
        f'{1e3 * statistics.median(single):.1f} ms for one pass (called in turn)'
    )


def bench_accuracy(
    model: ROPNet, base: RegistrarConfig, suites: dict[str, tuple[list[Pair], dict]]
) -> list[float]:
    """Prints one row per benchmark; returns the refinement times (s)."""
    refine_times: list[float] = []
    print(
        f'  {"benchmark":22s} {"pairs":>5s} {"points":>7s} | '
        f'{"network: rot deg / trans m":>27s} | {"network+ICP":>19s} | '
        f'{"ICP from identity":>19s} | {"fitness":>7s} {"valid":>5s} | '
        f'{"bf16-fp32: rot / trans":>23s} | {"bf16+ICP":>17s}'
    )
    for name, (pairs, overrides) in suites.items():
        config = replace_dotted(base, overrides)
        fp32 = Registrar(replace_dotted(config, {'network.bf16': False}), model=model)
        bf16 = Registrar(replace_dotted(config, {'network.bf16': True}), model=model)
        rows: dict[str, list[tuple[float, float]]] = {
            k: [] for k in ('net', 'icp', 'ident', 'dbf', 'bficp')
        }
        fitness, valid, points = [], 0, []
        for source, target, T_gt in pairs:
            src, tgt = fp32.prepare(source), fp32.prepare(target)
            points.append(source.shape[0])
            result: Registration = fp32.register(src, tgt)
            refine_times.append(result.timings_s['refine'])
            rows['net'].append(errors(result.T_coarse, T_gt))
            rows['icp'].append(errors(result.T_target_source, T_gt))
            fitness.append(result.fitness)
            valid += result.valid
            voxel = max(src.voxel_size_m, tgt.voxel_size_m)
            ident = point_to_plane_icp(
                src.points,
                tgt.points,
                tgt.normals,
                np.eye(4),
                max_corr_dist=config.refine.max_corr_voxels * voxel,
                final_corr_dist=config.refine.final_corr_voxels * voxel,
                fitness_dist=config.refine.fitness_distance_voxels * voxel,
                max_iters=config.refine.max_iters,
                target_tree=tgt.tree,
                source_normals=src.normals if config.refine.objective == 'symmetric' else None,
            )
            rows['ident'].append(errors(ident.T_target_source, T_gt))
            low = bf16.register(src, tgt)
            rows['dbf'].append(errors(low.T_coarse, result.T_coarse))
            rows['bficp'].append(errors(low.T_target_source, T_gt))

        def cell(key: str, rows: dict[str, list[tuple[float, float]]] = rows) -> str:
            rot = statistics.median(r for r, _ in rows[key])
            trans = statistics.median(t for _, t in rows[key])
            return f'{rot:8.3f} / {trans:8.4f}'

        print(
            f'  {name:22s} {len(pairs):5d} {int(statistics.median(points)):7d} | '
            f'{cell("net"):>27s} | {cell("icp"):>19s} | {cell("ident"):>19s} | '
            f'{statistics.median(fitness):7.3f} {valid:2d}/{len(pairs):<2d} | '
            f'{cell("dbf"):>23s} | {cell("bficp"):>17s}'
        )
    return refine_times


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--checkpoint', help='checkpoint (default: the packaged one)')
    parser.add_argument('--repeats', type=int, default=15)
    parser.add_argument('--threads', type=int, default=0, help='torch threads (0: default)')
    parser.add_argument('--skip-accuracy', action='store_true')
    parser.add_argument(
        '--compile',
        action='store_true',
        help='torch.compile the CG module and the transformer (after the FLOP count)',
    )
    return parser


def print_setup(origin: str, peaks: dict[str, float]) -> None:
    print(
        f'torch threads: {torch.get_num_threads()}; matmul peak: fp32 '
        f'{peaks["fp32"] / 1e9:.0f} GFLOP/s, bf16 {peaks["bf16"] / 1e9:.0f} GFLOP/s'
    )
    print(f'network: {origin}')
    print(
        f'medians over --repeats runs; default RegistrarConfig; load average '
        f'{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (other jobs inflate wall times)'
    )


def lidar_frames(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two consecutive street sweeps (0.1 s apart) of a 64-beam LiDAR, 100k points each."""
    lidar = street_scenario(0, sensor=SpinningLidar(num_beams=64, num_azimuths=2048))
    frame_a = scan(lidar.scene, lidar.sensor, lidar.pose_at(0.0), rng)[:100_000]
    frame_b = scan(lidar.scene, lidar.sensor, lidar.pose_at(0.1), rng)[:100_000]
    return frame_a, frame_b


def depth_frame(rng: np.random.Generator) -> np.ndarray:
    """A depth camera's frame of the turntable, 100k points."""
    depth = turntable_scenario(0, sensor=DepthCamera(width=960, height=720))
    return scan(depth.scene, depth.sensor, depth.pose_at(0.0), rng)[:100_000]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model, origin = load_network(args.checkpoint)
    if args.compile:
        origin += ', compiled (torch.compile) after the FLOP count'
    base = replace_dotted(RegistrarConfig(), {'network.checkpoint': args.checkpoint})
    peaks = {'fp32': matmul_peak(torch.float32), 'bf16': matmul_peak(torch.bfloat16)}
    print_setup(origin, peaks)
    print('preprocessing (one frame):')
    rng = np.random.default_rng(0)
    frame_a, frame_b = lidar_frames(rng)
    registrar = Registrar(base, model=model)
    bench_preprocess(registrar, frame_a, args.repeats)
    bench_preprocess(registrar, depth_frame(rng), args.repeats)

    print('network per pair (default: 2 TFMR iterations):')
    src, tgt = registrar.prepare(frame_b), registrar.prepare(frame_a)
    bench_network(model, base, src, tgt, args.repeats, peaks, compile_model=args.compile)

    refine_times = [registrar.register(src, tgt).timings_s['refine'] for _ in range(args.repeats)]
    print('feature candidate (FPFH + matching + FGR; only where a pair fits poorly):')
    bench_features(registrar, src, tgt, args.repeats)
    print(
        'network on turned copies of the source (one batch; only where a pair still fits poorly):'
    )
    bench_network_turns(registrar, src, tgt, args.repeats)
    if not args.skip_accuracy:
        print(
            'accuracy (medians over pairs; errors against the ground truth, bf16-fp32 is the '
            'network estimate of bf16 against fp32):'
        )
        refine_times += bench_accuracy(model, base, benchmarks())
    seconds = statistics.median(refine_times)
    print(
        f'refinement per pair: {seconds * 1e3:.1f} ms over {len(refine_times)} pairs '
        f'(budget 20 ms: {"ok" if seconds <= 0.02 else "OVER"}); load average '
        f'{os.getloadavg()[0]:.1f}'
    )
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
