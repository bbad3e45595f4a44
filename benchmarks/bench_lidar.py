"""Per-frame time and accuracy of the node's tracker on simulated rolling-shutter LiDAR sweeps.

The frames are made in-process like ``ropnet-simulate --scene street --rolling-shutter`` (the
same scenario, seeds and stamps; ``--size N`` swaps in a 32-beam LiDAR with enough azimuths for
about N points and cuts every sweep to exactly N points, keeping each point's time), or, with
``--scene turntable``, the depth camera orbiting objects. They go through
:class:`ropnet_ros.odometry.FrameTracker` with the registrar and tracker config the node builds
from its parameters (``--params FILE`` as ``ropnet-replay``'s, ``--set NAME=VALUE`` on top). Each
``process`` call is timed (deskewing, preparation, registration, the map update: what the
node's callback spends outside message conversion and publishing); the ATE is that of
:func:`ropnet_ros.trajectory.absolute_trajectory_error` (SE(3)-aligned) against the poses at the
stamps. The first frame is left out of the timings (it only prepares).

    python benchmarks/bench_lidar.py [--params config/lidar.yaml] \\
        [--set local_map.voxel_size_m=0.5] [--frames 200] [--rate-hz 10] [--speed 3] \\
        [--size 20000] [--repeat 1] [--json OUT]
    python benchmarks/bench_lidar.py --params config/lidar.yaml --bag BAG --ground-truth TUM
    python benchmarks/bench_lidar.py --params config/lidar.yaml --neighbours none,spin

``--backends numpy,small_gicp`` runs every variant once per local-map backend
(:mod:`ropnet_ros.odometry_map`), alternating within each round; ``--map-threads`` sets
small_gicp's OpenMP threads.

Run several settings in one call (``--variant NAME:PARAM=VALUE,PARAM=VALUE``, repeatable): the
variants run in turn, ``--repeat`` rounds, so a load that changes over the run touches each
alike. The machine's load average is printed before and after. ``--cache FILE.npz`` keeps the
simulated frames for the next call (the same frames for runs of different code).

``--bag BAG --ground-truth TUM`` takes recorded sweeps instead (``--topic``, default
``/ouster/points``; per-point ``t`` in ns after the stamp for deskewing), each scored against the
reference pose nearest its stamp (within 10 ms).

``--neighbours none,spin`` runs every variant once beside each kind of neighbour, alternating
within each round: ``none`` (a quiet machine), ``spin`` (one other process spinning a core: a
pure-Python busy loop, ``nice`` 0) or ``blas`` (one other process multiplying 1000 x 1000 matrices
in a loop with numpy on as many threads as there are CPUs, an OpenMP/BLAS pool that never
sleeps). The neighbour starts before the tracker is built and is ended after its last frame;
the row says which ran beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Self

import numpy as np
import torch

from ropnet_core.errors import RopnetError
from ropnet_ros.odometry import FrameTracker
from ropnet_ros.odometry_map import BACKENDS
from ropnet_ros.params import build_registrar, tracker_config
from ropnet_ros.replay import load_parameters
from ropnet_ros.scenes import SpinningLidar, make_scenario, scan_sweep
from ropnet_ros.simulate import SimulatedFrame, simulate_frames
from ropnet_ros.trajectory import Trajectory, absolute_trajectory_error, relative_pose_error


def parse_value(text: str) -> Any:
    """'true' -> True, '0.5' -> 0.5, '3' -> 3, else the string."""
    lowered = text.strip().lower()
    if lowered in ('true', 'false'):
        return lowered == 'true'
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_assignments(items: Sequence[str]) -> dict[str, Any]:
    """['a.b=1', ...] -> {'a.b': 1, ...}."""
    values = {}
    for item in items:
        name, sep, value = item.partition('=')
        if not sep:
            raise SystemExit(f'expected NAME=VALUE, got {item!r}')
        values[name.strip()] = parse_value(value)
    return values


NEIGHBOURS = {
    'none': None,
    'spin': 'while True: pass',
    'blas': (
        'import numpy as np\na = np.random.default_rng(0).random((1000, 1000))\nwhile True: a @ a'
    ),
}


class Neighbour:
    """Another busy process for the length of a ``with`` block (``kind`` of :data:`NEIGHBOURS`;
    ``none``: nothing runs)."""

    def __init__(self, kind: str) -> None:
        self.code = NEIGHBOURS[kind]
        self.process: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> Self:
        if self.code is not None:
            environment = {**os.environ, 'OMP_NUM_THREADS': str(os.cpu_count() or 1)}
            environment.pop('OMP_WAIT_POLICY', None)
            self.process = subprocess.Popen([sys.executable, '-c', self.code], env=environment)
            time.sleep(1.0)  # imported and busy before the first frame
        return self

    def __exit__(self, *exc: object) -> None:
        if self.process is not None:
            self.process.terminate()
            self.process.wait(timeout=10.0)


def bag_frames(bag: Path, ground_truth: Path, topic: str) -> list[Any]:
    """Recorded sweeps as :class:`ropnet_ros.simulate.SimulatedFrame` (float64 points, per-point
    times from ``t``), each with the reference pose nearest its stamp.

    Raises:
        RopnetError: the bag or the reference cannot be read, or a sweep has no reference pose
            within 10 ms.
    """
    from odometry_methods import read_frames

    from ropnet_core.errors import DatasetError
    from ropnet_ros.trajectory import associate, read_tum

    recorded = read_frames(bag, topic)
    reference = read_tum(ground_truth)
    stamps = Trajectory(recorded.stamps_ns, np.repeat(np.eye(4)[None], len(recorded.points), 0))
    index_sweep, index_reference = associate(stamps, reference)
    if len(index_sweep) != len(recorded.points):
        raise DatasetError(
            f'{ground_truth}: {len(index_sweep)} of {len(recorded.points)} sweeps have a '
            'reference pose within 10 ms'
        )
    pose_of = dict(zip(index_sweep.tolist(), index_reference.tolist()))
    return [
        SimulatedFrame(
            index,
            int(recorded.stamps_ns[index]),
            points,
            reference.poses[pose_of[index]],
            None if recorded.times_s is None else recorded.times_s[index],
        )
        for index, points in enumerate(recorded.points)
    ]


def make_frames(args: argparse.Namespace) -> list[Any]:
    """The simulated frames (:class:`ropnet_ros.simulate.SimulatedFrame`)."""
    if args.bag is not None:
        return bag_frames(args.bag, args.ground_truth, args.topic)
    if args.scene == 'turntable':
        scenario = make_scenario('turntable', args.seed)
        return list(simulate_frames(scenario, args.frames, args.rate_hz, args.seed))
    scenario = make_scenario(
        'street',
        args.seed,
        duration_s=(args.frames - 1) / args.rate_hz,
        rolling_shutter=True,
        speed_m_s=args.speed,
    )
    if args.size:
        beams = 32
        probe = scan_sweep(
            scenario.scene,
            SpinningLidar(num_beams=beams, num_azimuths=512),
            scenario.pose_at,
            0.0,
            1.0 / args.rate_hz,
            np.random.default_rng(args.seed),
        )[0]
        hit_fraction = max(len(probe) / (beams * 512), 0.05)
        azimuths = math.ceil(1.1 * args.size / (beams * hit_fraction))
        scenario = dataclasses.replace(
            scenario, sensor=SpinningLidar(num_beams=beams, num_azimuths=azimuths)
        )
    frames = list(simulate_frames(scenario, args.frames, args.rate_hz, args.seed))
    if args.size:
        rng = np.random.default_rng([args.seed, args.size])
        cut = []
        for frame in frames:
            keep = np.arange(len(frame.points))
            if len(keep) > args.size:
                keep = np.sort(rng.choice(len(keep), args.size, replace=False))
            cut.append(
                dataclasses.replace(frame, points=frame.points[keep], times_s=frame.times_s[keep])
            )
        frames = cut
    return frames


def cached_frames(args: argparse.Namespace) -> list[Any]:
    """:func:`make_frames`, read from ``--cache`` when it exists (else written there)."""
    if args.cache is None:
        return make_frames(args)
    if args.cache.exists():
        with np.load(args.cache, allow_pickle=False) as data:
            ends = np.cumsum(data['counts'])[:-1]
            times = np.split(data['times_s'], ends) if 'times_s' in data else None
            return [
                SimulatedFrame(
                    index, int(stamp), points, pose, None if times is None else times[index]
                )
                for index, (stamp, points, pose) in enumerate(
                    zip(data['stamps_ns'], np.split(data['points'], ends), data['poses'])
                )
            ]
    frames = make_frames(args)
    arrays = {
        'stamps_ns': np.array([f.stamp_ns for f in frames], dtype=np.int64),
        'points': np.concatenate([f.points for f in frames]),
        'counts': np.array([len(f.points) for f in frames]),
        'poses': np.stack([f.T_world_sensor for f in frames]),
    }
    if frames[0].times_s is not None:
        arrays['times_s'] = np.concatenate([f.times_s for f in frames])
    np.savez(args.cache, **arrays)
    return frames


def run_variant(
    values: dict[str, Any],
    frames: list[Any],
    backend: str = 'auto',
    map_threads: int = 1,
    neighbour: str = 'none',
) -> dict[str, Any]:
    """One pass of the frames through a fresh tracker, beside ``neighbour``; times, network
    frames and errors."""
    values = {**values, 'local_map.backend': backend, 'local_map.num_threads': map_threads}
    settings = load_parameters(values)
    seconds, poses, statuses, registrars = [], [], [], []
    with Neighbour(neighbour):
        load_start = os.getloadavg()[0]
        tracker = FrameTracker(build_registrar(settings), tracker_config(settings))
        for frame in frames:
            networks = tracker.num_frame_registrations
            start = time.perf_counter()
            result = tracker.process(frame.points, frame.stamp_ns, frame.times_s)
            seconds.append(time.perf_counter() - start)
            poses.append(result.T_odom_current)
            statuses.append(result.status.value)
            registrars.append(tracker.num_frame_registrations > networks)
        load_end = os.getloadavg()[0]
    stamps = np.array([f.stamp_ns for f in frames], dtype=np.int64)
    estimate = Trajectory(stamps, np.stack(poses))
    truth = Trajectory(stamps, np.stack([f.T_world_sensor for f in frames]))
    ate = absolute_trajectory_error(estimate, truth)
    rpe = relative_pose_error(estimate, truth)
    ms = 1e3 * np.asarray(seconds[1:])
    map_ms = ms[~np.asarray(registrars[1:], dtype=bool)]
    return {
        'neighbour': neighbour,
        'median_ms': float(np.median(ms)),
        'p95_ms': float(np.percentile(ms, 95)),
        'max_ms': float(ms.max()),
        'timed_frames': len(ms),
        'map_median_ms': float(np.median(map_ms)) if len(map_ms) else math.nan,
        'map_p95_ms': float(np.percentile(map_ms, 95)) if len(map_ms) else math.nan,
        'network_ms': [float(x) for x in ms[np.asarray(registrars[1:], dtype=bool)]],
        'ate_m': float(ate.stats.rmse),
        'rpe_m': float(rpe.translation.rmse),
        'rpe_deg': float(rpe.rotation.rmse),
        'network_frames': int(tracker.num_frame_registrations),
        'map_frames': int(tracker.num_map_registrations),
        'prepared_frames': int(tracker.num_prepared),
        'not_ok': int(sum(s not in ('ok', 'first') for s in statuses)),
        'backend': tracker.local_map.backend if tracker.local_map is not None else '',
        'load_average': [load_start, load_end],
    }


def median_p95(rows: list[dict[str, Any]]) -> float:
    """The median over rounds of the per-round p95 (ms)."""
    return float(np.median([r['p95_ms'] for r in rows]))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--params', help='node parameter YAML (as ropnet-replay --params)')
    parser.add_argument('--set', action='append', default=[], help='NAME=VALUE on top')
    parser.add_argument(
        '--variant', action='append', default=[], help='NAME:PARAM=VALUE,... (repeatable)'
    )
    parser.add_argument('--scene', choices=('street', 'turntable'), default='street')
    parser.add_argument('--frames', type=int, default=200)
    parser.add_argument('--rate-hz', type=float, default=10.0)
    parser.add_argument('--speed', type=float, default=3.0, help='street speed (m/s)')
    parser.add_argument('--size', type=int, default=0, help='points per sweep; 0: as simulated')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--repeat', type=int, default=1, help='rounds over the variants')
    parser.add_argument('--threads', type=int, default=0, help='torch threads; 0: as is')
    parser.add_argument(
        '--backends', default='auto', help=f'comma list of local-map backends of {BACKENDS}'
    )
    parser.add_argument('--map-threads', type=int, default=1, help="small_gicp's threads")
    parser.add_argument(
        '--neighbours',
        default='none',
        help=f'comma list of neighbours to alternate, of {tuple(NEIGHBOURS)}',
    )
    parser.add_argument('--bag', type=Path, help='recorded sweeps (rosbag2) instead of the sim')
    parser.add_argument('--ground-truth', type=Path, help='TUM reference poses of --bag')
    parser.add_argument('--topic', default='/ouster/points', help='PointCloud2 topic of --bag')
    parser.add_argument('--json', type=Path, help='write the results here')
    parser.add_argument(
        '--cache', type=Path, help='frames file (.npz): read when it exists, else written'
    )
    return parser


def variant_runs(
    args: argparse.Namespace, neighbours: list[str]
) -> dict[str, tuple[dict[str, Any], str, str]]:
    """Every variant (``base`` without ``--variant``) with every backend and neighbour, by
    name (the backend and the neighbour in it where there are several)."""
    variants = {'base': {}}
    for item in args.variant:
        name, _, assignments = item.partition(':')
        variants[name] = parse_assignments([a for a in assignments.split(',') if a])
    if args.variant:
        variants.pop('base')
    backends = [b.strip() for b in args.backends.split(',') if b.strip()]
    return {
        '/'.join(
            [name]
            + ([backend] if len(backends) > 1 else [])
            + ([neighbour] if len(neighbours) > 1 else [])
        ): (values, backend, neighbour)
        for name, values in variants.items()
        for backend in backends
        for neighbour in neighbours
    }


def run_rounds(
    args: argparse.Namespace,
    base: dict[str, Any],
    runs: dict[str, tuple[dict[str, Any], str, str]],
    frames: list[Any],
) -> dict[str, list[dict[str, Any]]]:
    """``--repeat`` rounds over the runs, each row printed as it ends; the rows per run."""
    results: dict[str, list[dict[str, Any]]] = {name: [] for name in runs}
    for round_index in range(args.repeat):
        for name, (values, backend, neighbour) in runs.items():
            row = run_variant({**base, **values}, frames, backend, args.map_threads, neighbour)
            results[name].append(row)
            figures = ', '.join(
                f'{k} {v:.4g}' if isinstance(v, float) else f'{k} {v}'
                for k, v in row.items()
                if k != 'load_average'
            )
            figures += ', load {:.2f}-{:.2f}'.format(*row['load_average'])
            print(f'[{round_index}] {name}: {figures}', flush=True)
    return results


def print_summary(results: dict[str, list[dict[str, Any]]], neighbours: list[str]) -> None:
    """The p95 of every round per run and, with busy neighbours beside a quiet one, each busy
    round's p95 over the quiet round's."""
    print(f'load {os.getloadavg()}')
    for name, rows in results.items():
        if not rows:
            continue
        p95 = ', '.join(f'{r["p95_ms"]:.1f}' for r in rows)
        print(f'{name}: p95 per round {p95} ms; median of the rounds {median_p95(rows):.1f} ms')
    if len(neighbours) > 1 and 'none' in neighbours:
        for name, rows in results.items():
            quiet = name.rsplit('/', 1)[0] + '/none'
            if name != quiet and quiet in results:
                ratios = [
                    busy['p95_ms'] / calm['p95_ms'] for busy, calm in zip(rows, results[quiet])
                ]
                text = ', '.join(f'{r:.2f}' for r in ratios)
                print(f'{name} p95 / quiet p95, round by round: {text}')


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    neighbours = [n.strip() for n in args.neighbours.split(',') if n.strip()]
    if not neighbours or set(neighbours) - set(NEIGHBOURS):
        parser.error(f'--neighbours: choose from {tuple(NEIGHBOURS)}')
    if (args.bag is None) != (args.ground_truth is None):
        parser.error('--bag and --ground-truth go together')
    if args.threads:
        torch.set_num_threads(args.threads)
    base = {}
    if args.params:
        base = dict(load_parameters(args.params).values)
    base.update(parse_assignments(args.set))
    runs = variant_runs(args, neighbours)
    try:
        frames = cached_frames(args)
    except RopnetError as err:
        print(f'bench_lidar: {err}', file=sys.stderr)
        return 1
    points = int(np.median([len(f.points) for f in frames]))
    print(
        f'{len(frames)} frames, median {points} points, cpu '
        f'{torch.backends.cpu.get_cpu_capability()}, torch threads {torch.get_num_threads()}, '
        f'load {os.getloadavg()}',
        flush=True,
    )
    try:
        results = run_rounds(args, base, runs, frames)
    except RopnetError as err:
        print(f'bench_lidar: {err}', file=sys.stderr)
        return 1
    print_summary(results, neighbours)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + '\n', encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
