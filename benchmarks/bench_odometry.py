"""Odometry accuracy and speed on the simulated scenes.

For each scene (``turntable``, ``street``) the script simulates a sequence with
:func:`ropnet_ros.simulate.write_simulation`, replays it through the node's tracker with
:func:`ropnet_ros.replay.replay` (ROPNet, the node's default parameters, the given checkpoint) and
runs two classical odometries on the same frames read back from the bag:

* KISS-ICP's Python pipeline (``kiss_icp.kiss_icp.KissICP``: constant-velocity prediction,
  point-to-point ICP against a local voxel map, adaptive threshold; no deskewing, the simulated
  scans are instantaneous);
* plain Open3D point-to-plane ICP, frame to previous frame: voxel downsampling, normals (hybrid
  radius search, 30 neighbours), ``registration_icp`` with
  ``TransformationEstimationPointToPlane`` starting from the identity (no motion prior, like
  ROPNet's frame-to-frame registration).

With ``--rolling-shutter`` small_gicp's frame-to-frame odometry joins them (``small_gicp.align``
of each sweep onto the previous one, both as measured, not deskewed, with small_gicp's own
preprocessing: ``preprocess_points`` at its default 0.25 m voxel and 10 neighbours, a k-d tree
on the target, correspondences within 1 m, 20 iterations), point-to-plane (``PLANE_ICP``) and
GICP, from the constant-velocity prediction (the last relative motion), as small_gicp's
odometry example starts each sweep. Its poses are scored at the header stamps.

Every trajectory is scored by :mod:`ropnet_ros.trajectory` against the ground truth: ATE (RMSE of
the positions after SE(3) Umeyama alignment) and RPE between consecutive frames (translation RMSE
in m, rotation RMSE in deg); with ``evo`` importable the same figures are recomputed with
``evo.core.metrics.APE`` / ``RPE`` as a cross-check. Frames/s: for ROPNet the replay's own
figure (wall time of reading, registering and writing the output bag); for the baselines the
frames over the time of their per-frame calls (frames already in memory).

Lengths of the baselines per scene (m; KISS-ICP is made for LiDAR, so on the turntable, an
object of about 0.6 m seen from 0.9 m, its voxel and thresholds are scaled down):

============================  =========  ======
parameter                     turntable  street
============================  =========  ======
KISS data.min/max_range       0.2 / 3.0  0.5 / 40 (the sensors' limits)
KISS mapping.voxel_size       0.01       0.4 (KISS-ICP's max_range / 100)
KISS initial_threshold        0.05       2.0 (KISS-ICP's default)
KISS min_motion_th            0.005      0.1 (KISS-ICP's default)
Open3D voxel                  0.01       0.3
Open3D normal radius          0.03       1.0
Open3D max. corr. distance    0.05       1.0
============================  =========  ======

Runs in an environment with the ``benchmark`` extra (open3d, kiss-icp, evo)::

    python benchmarks/bench_odometry.py --output OUT [--frames 60] \\
        [--scenes turntable,street] [--checkpoint PATH] [--threads 1] [--overwrite] \\
        [--param registration.refine_starts=0 ...]
    python benchmarks/bench_odometry.py --output OUT --rolling-shutter --frames 200 \\
        [--rate-hz 10] [--speed 3] [--params config/lidar.yaml] [--threads 2] [--rounds 2]

``OUT`` receives per scene ``SCENE/simulation/`` (bag, ground truth), ``SCENE/ropnet/`` (the
replay's outputs) and ``SCENE/METHOD.tum``, and ``results.json`` and ``results.md`` (the tables).
A method that cannot run (import failure, missing checkpoint) is reported as unavailable with
the error.

``--rolling-shutter`` benchmarks the street as ``ropnet-simulate --scene street
--rolling-shutter`` writes it (``--rate-hz``, ``--speed``): every point carries its time after
the stamp (``t``, ns). Then

* the node's tracker (:class:`ropnet_ros.odometry.FrameTracker`, built from ``--params FILE``
  and ``--param`` as ``ropnet-replay --params``) and KISS-ICP run on the same frames in memory,
  each ``process`` / ``register_frame`` call timed, alternating for ``--rounds`` rounds; the
  per-sweep median and p95 leave out the first frame (it only prepares);
* KISS-ICP runs with its default config (``kiss_icp.config.load_config(None)``: range 0-100 m,
  voxel 1 m, deskewing on) and the per-point times in seconds. KISS-ICP normalises a sweep's
  times to [0, 1] and deskews onto 1, the instant of the sweep's latest point: its poses are
  scored against the true poses at those instants (``KISS-ICP``) and, for comparison, at the
  header stamps (``KISS-ICP at the stamps``). The tracker's poses refer to the header stamp and
  are scored there;
* the replay (``ropnet-replay`` with the same parameters) cross-checks the tracker's ATE and adds
  its latency (message conversion and output messages included), and Open3D ICP runs as above.

``OMP_WAIT_POLICY`` is set to ``PASSIVE`` unless given (OpenMP threads do not spin against
torch's); torch, KISS-ICP and OpenMP all get ``--threads``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from odometry_methods import (
    SCENE_SETTINGS,
    SMALL_GICP_TYPES,
    TIME_FIELD,
    BagFrames,
    MethodRun,
    read_frames,
    run_kiss_icp,
    run_open3d_icp,
    run_ropnet,
    run_small_gicp,
    run_tracker,
)
from odometry_report import evaluate, frame_times, markdown, table_lines
from overrides import parse_overrides

from ropnet_core.errors import CheckpointError, DatasetError, RopnetError
from ropnet_ros.trajectory import Trajectory, read_tum, write_tum

METHODS = ('ropnet', 'kiss_icp', 'open3d_icp')


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------


def bench_scene(
    scene: str,
    output: Path,
    frames: int,
    seed: int,
    checkpoint: str,
    threads: int,
    parameters: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Simulate ``scene``, run the three odometries, score them; returns the scene's report."""
    from ropnet_ros.simulate import write_simulation

    settings = SCENE_SETTINGS[scene]
    start = time.perf_counter()
    simulation = write_simulation(
        output / 'simulation', scene=scene, num_frames=frames, seed=seed, overwrite=True
    )
    report: dict[str, Any] = {
        'scene': scene,
        'frames': simulation.num_frames,
        'points_per_frame': simulation.num_points / max(simulation.num_frames, 1),
        'simulation_s': time.perf_counter() - start,
        'baseline_settings': asdict(settings),
        'rows': [],
    }
    truth = read_tum(simulation.tum_path)
    clouds = read_frames(simulation.bag_path)

    try:
        ropnet, summary = run_ropnet(
            simulation.bag_path, simulation.tum_path, output / 'ropnet', checkpoint, parameters
        )
    except CheckpointError as err:
        report['rows'].append({'method': 'ropnet', 'available': False, 'error': str(err)})
    else:
        row = evaluate('ropnet', ropnet, truth, summary['frames'])
        row['frames_per_s'] = summary['frames_per_s']
        row.update(
            latency_s=summary['latency_s'],
            registered=summary['registered'],
            invalid=summary['invalid'],
            reinitialisations=summary['reinitialisations'],
            replay_ground_truth=summary['ground_truth'],
        )
        report['rows'].append(row)

    baselines = (
        ('kiss_icp', lambda: run_kiss_icp(clouds, settings, threads)),
        ('open3d_icp', lambda: run_open3d_icp(clouds, settings)),
    )
    for name, runner in baselines:
        try:
            run = runner()
        except ImportError as err:
            report['rows'].append({'method': name, 'available': False, 'error': str(err)})
            continue
        write_tum(output / f'{name}.tum', run.trajectory)
        report['rows'].append(evaluate(name, run, truth, len(clouds.points)))
    return report


def truth_at(pose_at: Any, stamps_ns: np.ndarray) -> Trajectory:
    """The simulated true poses at ``stamps_ns`` (``pose_at``: seconds after the first frame)."""
    from ropnet_ros.simulate import START_STAMP_NS

    poses = [pose_at((int(stamp) - START_STAMP_NS) * 1e-9) for stamp in stamps_ns]
    return Trajectory(np.asarray(stamps_ns, dtype=np.int64), np.stack(poses))


def timing_round(
    frames: BagFrames, parameters: dict[str, Any], threads: int
) -> tuple[dict[str, Any], MethodRun, MethodRun, dict[str, Any], dict[str, MethodRun]]:
    """One round: the tracker, KISS-ICP (defaults, deskewing with the per-point times), then
    small_gicp frame to frame (each registration type; skipped where small_gicp is missing)."""
    load = os.getloadavg()[0]
    ours, counts = run_tracker(frames, parameters)
    kiss = run_kiss_icp(frames, None, threads)
    peers: dict[str, MethodRun] = {}
    for name, registration_type in SMALL_GICP_TYPES.items():
        try:
            peers[name] = run_small_gicp(frames, registration_type, threads)
        except ImportError as err:
            print(f'{name}: {err}', file=sys.stderr)
    row = {
        'load_average_start': load,
        'load_average_end': os.getloadavg()[0],
        'ropnet_tracker': frame_times(ours),
        'kiss_icp': frame_times(kiss),
        **{name: frame_times(run) for name, run in peers.items()},
    }
    for key in ('median_ms', 'p95_ms'):
        row[f'ratio_{key[:-3]}'] = row['ropnet_tracker'][key] / row['kiss_icp'][key]
    return row, ours, kiss, counts, peers


def rolling_shutter_rows(
    frames: BagFrames,
    truth: Trajectory,
    pose_at: Any,
    runs: tuple[MethodRun, MethodRun],
    peers: dict[str, MethodRun] | None = None,
) -> list[dict[str, Any]]:
    """Rows of the tracker (scored at the stamps), KISS-ICP (at its instants and at the
    stamps) and the small_gicp peers (at the stamps), from one timing round."""
    ours, kiss = runs
    count = len(frames.points)
    at_stamps = MethodRun(Trajectory(frames.stamps_ns, kiss.trajectory.poses), kiss.seconds)
    rows = [
        evaluate('ropnet_tracker', ours, truth, count),
        evaluate('kiss_icp', kiss, truth_at(pose_at, kiss.trajectory.stamps_ns), count),
        evaluate('kiss_icp_at_stamps', at_stamps, truth, count),
    ]
    rows[0]['frame_ms'] = frame_times(ours)
    rows[1]['frame_ms'] = frame_times(kiss)
    offsets_ms = 1e-6 * (kiss.trajectory.stamps_ns - frames.stamps_ns)
    rows[1]['pose_instant_after_stamp_ms'] = float(np.median(offsets_ms))
    for name, run in (peers or {}).items():
        rows.append(evaluate(name, run, truth, count))
        rows[-1]['frame_ms'] = frame_times(run)
    return rows


def simulate_rolling_shutter(
    output: Path, args: argparse.Namespace
) -> tuple[Any, Any, Trajectory, BagFrames]:
    """The street as ``ropnet-simulate --scene street --rolling-shutter`` writes it; returns the
    scenario, the simulation, its ground truth and its frames read back from the bag.

    Raises:
        DatasetError: the bag's clouds carry no per-point times.
    """
    from ropnet_ros.scenes import make_scenario
    from ropnet_ros.simulate import write_simulation

    scenario = make_scenario(
        'street',
        args.seed,
        duration_s=(args.frames - 1) / args.rate_hz,
        rolling_shutter=True,
        speed_m_s=args.speed,
    )
    simulation = write_simulation(
        output / 'simulation',
        scene='street',
        num_frames=args.frames,
        seed=args.seed,
        rate_hz=args.rate_hz,
        overwrite=True,
        scenario=scenario,
    )
    truth = read_tum(simulation.tum_path)
    frames = read_frames(simulation.bag_path)
    if frames.times_s is None:
        raise DatasetError(f'{simulation.bag_path} has no per-point {TIME_FIELD!r} field')
    return scenario, simulation, truth, frames


def timing_rounds(
    output: Path,
    args: argparse.Namespace,
    parameters: dict[str, Any],
    frames: BagFrames,
    truth: Trajectory,
    pose_at: Any,
    report: dict[str, Any],
) -> None:
    """``args.rounds`` alternating timing rounds into ``report['rounds']``, each printed as it
    ends; the first round's runs give the scene's rows and trajectory files."""
    for index in range(args.rounds):
        row, ours, kiss, counts, peers = timing_round(frames, parameters, args.threads)
        report['rounds'].append(row)
        print(f'round {index}: {json.dumps(row)}', flush=True)
        if index == 0:
            report['rows'] = rolling_shutter_rows(frames, truth, pose_at, (ours, kiss), peers)
            report['rows'][0].update(counts)
            write_tum(output / 'ropnet_tracker.tum', ours.trajectory)
            write_tum(output / 'kiss_icp.tum', kiss.trajectory)
            for name, run in peers.items():
                write_tum(output / f'{name}.tum', run.trajectory)


def bench_rolling_shutter(
    output: Path, args: argparse.Namespace, parameters: dict[str, Any]
) -> dict[str, Any]:
    """The rolling-shutter street: simulate, alternate the tracker and KISS-ICP for
    ``args.rounds`` rounds, then the replay and Open3D ICP; returns the scene's report."""
    scenario, simulation, truth, frames = simulate_rolling_shutter(output, args)
    report: dict[str, Any] = {
        'scene': f'street, rolling shutter, {args.rate_hz:g} Hz',
        'frames': simulation.num_frames,
        'points_per_frame': simulation.num_points / max(simulation.num_frames, 1),
        'rounds': [],
    }
    timing_rounds(output, args, parameters, frames, truth, scenario.pose_at, report)
    replay_run, summary = run_ropnet(
        simulation.bag_path, simulation.tum_path, output / 'ropnet', args.checkpoint, parameters
    )
    replay_row = evaluate('ropnet', replay_run, truth, summary['frames'])
    replay_row.update(latency_s=summary['latency_s'], frames_per_s=summary['frames_per_s'])
    report['rows'].append(replay_row)
    report['rows'].append(
        evaluate(
            'open3d_icp',
            run_open3d_icp(frames, SCENE_SETTINGS['street']),
            truth,
            len(frames.points),
        )
    )
    return report


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--output', type=Path, required=True, help='output folder')
    parser.add_argument('--scenes', help='comma list of scenes (default: turntable,street)')
    parser.add_argument('--frames', type=int, default=60, help='frames per scene')
    parser.add_argument('--seed', type=int, default=0, help='scene layout and noise seed')
    parser.add_argument(
        '--checkpoint',
        default='',
        help='ROPNet checkpoint (node parameter; default: the packaged one)',
    )
    parser.add_argument(
        '--threads', type=int, default=1, help='threads of torch, KISS-ICP and Open3D (OpenMP)'
    )
    parser.add_argument('--params', help='node parameter YAML for ROPNet (as ropnet-replay)')
    parser.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='NAME=VALUE',
        help='a register_node parameter for the ROPNet replay, e.g. '
        'registration.refine_starts=0 (repeatable; YAML values, on top of --params)',
    )
    parser.add_argument(
        '--rolling-shutter',
        action='store_true',
        help='the rolling-shutter street: tracker and KISS-ICP (deskewing) timed side by side',
    )
    parser.add_argument('--rate-hz', type=float, default=10.0, help='frame rate (Hz)')
    parser.add_argument('--speed', type=float, help='street speed (m/s; default 3)')
    parser.add_argument('--rounds', type=int, default=1, help='alternating timing rounds')
    parser.add_argument('--json', type=Path, help='JSON report (default: OUTPUT/results.json)')
    parser.add_argument('--overwrite', action='store_true', help='reuse an existing --output')
    return parser


def parse_args(argv: Sequence[str] | None) -> tuple[argparse.Namespace, dict[str, Any]]:
    """The command line and the node parameters of the ROPNet runs (``--params``, ``--param``)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    scenes = [s for s in (args.scenes or 'turntable,street').split(',') if s]
    if args.rolling_shutter:
        scenes = [s for s in (args.scenes or 'street').split(',') if s]
        if scenes != ['street']:
            parser.error('--rolling-shutter simulates the street only')
    unknown = sorted(set(scenes) - set(SCENE_SETTINGS))
    if unknown or not scenes:
        parser.error(f'--scenes: unknown {unknown}; choose from {sorted(SCENE_SETTINGS)}')
    if args.frames < 2 or args.threads < 1 or args.rounds < 1 or not args.rate_hz > 0:
        parser.error('--frames must be >= 2, --threads and --rounds >= 1, --rate-hz > 0')
    if args.output.exists() and not args.overwrite:
        parser.error(f'{args.output} exists; pass --overwrite to reuse it')
    args.scene_list = scenes
    parameters = parse_overrides(parser, '--param', args.param)
    args.overrides = dict(parameters)
    if args.params:
        from ropnet_ros.replay import load_parameters

        try:
            base = dict(load_parameters(args.params).values)
        except RopnetError as err:
            parser.error(f'--params: {err}')
        parameters = {**base, **parameters}
    return args, parameters


def machine_load() -> str:
    """``uptime``'s line, or the load averages where it cannot run."""
    import subprocess

    try:
        return subprocess.run(
            ['uptime'], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return 'load average: ' + ', '.join(f'{x:.2f}' for x in os.getloadavg())


def start_results(args: argparse.Namespace, cpu_capability: str) -> dict[str, Any]:
    """The report's settings and the machine's state before the first scene."""
    return {
        'checkpoint': args.checkpoint or 'packaged default',
        'overrides': args.overrides,
        'params_file': args.params,
        'threads': args.threads,
        'omp_wait_policy': os.environ['OMP_WAIT_POLICY'],
        'cpu_capability': cpu_capability,
        'frames': args.frames,
        'seed': args.seed,
        'cpus': os.cpu_count(),
        'load_average_start': os.getloadavg()[0],
        'uptime_start': machine_load(),
        'platform': platform.platform(),
        'scenes': [],
    }


def run_scene(scene: str, args: argparse.Namespace, parameters: dict[str, Any]) -> dict[str, Any]:
    """One scene's report, in the mode the command line asks for."""
    print(f'{scene}: simulating {args.frames} frames and running the odometries', flush=True)
    if args.rolling_shutter:
        return bench_rolling_shutter(args.output / scene, args, parameters)
    return bench_scene(
        scene,
        args.output / scene,
        args.frames,
        args.seed,
        args.checkpoint,
        args.threads,
        parameters,
    )


def write_results(results: dict[str, Any], args: argparse.Namespace) -> None:
    """The report as JSON (``--json`` or OUTPUT/results.json) and as OUTPUT/results.md."""
    json_path = args.json or args.output / 'results.json'
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(results, indent=2) + '\n', encoding='utf-8')
    (args.output / 'results.md').write_text(markdown(results) + '\n', encoding='utf-8')
    print(f'results written to {json_path} and {args.output / "results.md"}')


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns 0, or 1 on an error."""
    args, parameters = parse_args(argv)
    # Before torch and open3d are imported: their OpenMP runtimes read these once.
    os.environ['OMP_NUM_THREADS'] = str(args.threads)
    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
    import torch

    torch.set_num_threads(args.threads)
    results = start_results(args, torch.backends.cpu.get_cpu_capability())
    print(f'{results["cpu_capability"]}, {args.threads} thread(s); {results["uptime_start"]}')
    try:
        for scene in args.scene_list:
            report = run_scene(scene, args, parameters)
            results['scenes'].append(report)
            print('\n'.join(table_lines(report)) + '\n', flush=True)
    except RopnetError as err:
        print(f'bench_odometry: error: {err}', file=sys.stderr)
        return 1
    results['load_average_end'] = os.getloadavg()[0]
    results['uptime_end'] = machine_load()
    print(results['uptime_end'])
    write_results(results, args)
    return 0


if __name__ == '__main__':
    sys.exit(main())
