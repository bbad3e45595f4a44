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

``OUT`` receives per scene ``SCENE/simulation/`` (bag, ground truth), ``SCENE/ropnet/`` (the
replay's outputs) and ``SCENE/METHOD.tum``, and ``results.json`` and ``results.md`` (the tables).
A method that cannot run (import failure, missing checkpoint) is reported as unavailable with
the error.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from overrides import parse_overrides

from ropnet_core.errors import CheckpointError, DatasetError, InputError, RopnetError
from ropnet_ros.trajectory import (
    Trajectory,
    absolute_trajectory_error,
    associate,
    read_tum,
    relative_pose_error,
    write_tum,
)

METHODS = ('ropnet', 'kiss_icp', 'open3d_icp')
LABELS = {'ropnet': 'ROPNet (replay)', 'kiss_icp': 'KISS-ICP', 'open3d_icp': 'Open3D p2plane ICP'}
POINTS_TOPIC = '/points'


@dataclass(frozen=True)
class BaselineSettings:
    """Lengths (m) of the classical odometries on one scene (see the module docstring)."""

    kiss_min_range_m: float
    kiss_max_range_m: float
    kiss_voxel_size_m: float
    kiss_initial_threshold_m: float
    kiss_min_motion_m: float
    open3d_voxel_m: float
    open3d_normal_radius_m: float
    open3d_max_corr_m: float
    open3d_normal_neighbors: int = 30
    open3d_max_iters: int = 50


SCENE_SETTINGS = {
    'turntable': BaselineSettings(
        kiss_min_range_m=0.2,
        kiss_max_range_m=3.0,
        kiss_voxel_size_m=0.01,
        kiss_initial_threshold_m=0.05,
        kiss_min_motion_m=0.005,
        open3d_voxel_m=0.01,
        open3d_normal_radius_m=0.03,
        open3d_max_corr_m=0.05,
    ),
    'street': BaselineSettings(
        kiss_min_range_m=0.5,
        kiss_max_range_m=40.0,
        kiss_voxel_size_m=0.4,
        kiss_initial_threshold_m=2.0,
        kiss_min_motion_m=0.1,
        open3d_voxel_m=0.3,
        open3d_normal_radius_m=1.0,
        open3d_max_corr_m=1.0,
    ),
}


@dataclass(frozen=True)
class MethodRun:
    """Poses of one odometry over a sequence.

    Attributes:
        trajectory: ``T_odom_sensor`` per frame, stamped like the frames.
        seconds: wall time of the method's per-frame calls (s).
    """

    trajectory: Trajectory
    seconds: float


# ---------------------------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------------------------


def read_frames(bag_path: Path, topic: str = POINTS_TOPIC) -> tuple[np.ndarray, list[np.ndarray]]:
    """The clouds of ``topic`` in a rosbag2.

    Returns:
        ``(stamps_ns (F,) int64 header stamps, [(N, 3) float64 points (m)] * F)``.

    Raises:
        DatasetError: the bag cannot be read or has no message on ``topic``.
    """
    from rosbags.rosbag2 import Reader, ReaderError
    from rosbags.typesys import Stores, get_typestore

    from ropnet_ros.messages import stamp_to_ns
    from ropnet_ros.pointcloud2 import cloud_to_xyz

    typestore = get_typestore(Stores.ROS2_JAZZY)
    stamps: list[int] = []
    frames: list[np.ndarray] = []
    try:
        with Reader(bag_path) as reader:
            connections = [c for c in reader.connections if c.topic == topic]
            for connection, _, data in reader.messages(connections=connections):
                msg = typestore.deserialize_cdr(data, connection.msgtype)
                stamps.append(stamp_to_ns(msg.header.stamp))
                frames.append(cloud_to_xyz(msg, dtype=np.float64).points)
    except (ReaderError, OSError) as err:
        raise DatasetError(f'cannot read {bag_path}: {err}') from err
    if not frames:
        raise DatasetError(f'{bag_path} has no message on {topic}')
    return np.asarray(stamps, dtype=np.int64), frames


# ---------------------------------------------------------------------------------------------
# Methods
# ---------------------------------------------------------------------------------------------


def import_module(name: str) -> ModuleType:
    """Import ``name``; ImportError says what failed (shared-library failures included)."""
    import importlib

    try:
        return importlib.import_module(name)
    except (ImportError, OSError) as err:
        raise ImportError(f'{name} cannot be imported: {type(err).__name__}: {err}') from err


def run_kiss_icp(
    stamps_ns: np.ndarray, frames: list[np.ndarray], settings: BaselineSettings, threads: int
) -> MethodRun:
    """KISS-ICP's Python pipeline on the frames (pose of the first frame: identity).

    Raises:
        ImportError: kiss-icp is missing or broken.
    """
    kiss = import_module('kiss_icp.kiss_icp')
    kiss_config = import_module('kiss_icp.config')
    config = kiss_config.KISSConfig()
    config.data.min_range = settings.kiss_min_range_m
    config.data.max_range = settings.kiss_max_range_m
    config.data.deskew = False
    config.mapping.voxel_size = settings.kiss_voxel_size_m
    config.adaptive_threshold.initial_threshold = settings.kiss_initial_threshold_m
    config.adaptive_threshold.min_motion_th = settings.kiss_min_motion_m
    config.registration.max_num_threads = threads
    odometry = kiss.KissICP(config)
    poses = []
    start = time.perf_counter()
    for points in frames:
        odometry.register_frame(points, np.zeros(len(points)))
        poses.append(np.array(odometry.last_pose, dtype=np.float64))
    seconds = time.perf_counter() - start
    return MethodRun(Trajectory(stamps_ns, np.stack(poses)), seconds)


def run_open3d_icp(
    stamps_ns: np.ndarray, frames: list[np.ndarray], settings: BaselineSettings
) -> MethodRun:
    """Open3D point-to-plane ICP of each frame onto the previous one, from the identity.

    Raises:
        ImportError: open3d is missing or broken.
    """
    o3d = import_module('open3d')
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    registration = o3d.pipelines.registration
    normals = o3d.geometry.KDTreeSearchParamHybrid(
        radius=settings.open3d_normal_radius_m, max_nn=settings.open3d_normal_neighbors
    )
    criteria = registration.ICPConvergenceCriteria(max_iteration=settings.open3d_max_iters)
    estimation = registration.TransformationEstimationPointToPlane()

    def downsampled(points: np.ndarray) -> Any:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud = cloud.voxel_down_sample(settings.open3d_voxel_m)
        cloud.estimate_normals(normals)
        return cloud

    start = time.perf_counter()
    previous = downsampled(frames[0])
    poses = [np.eye(4)]
    for points in frames[1:]:
        current = downsampled(points)
        result = registration.registration_icp(
            current, previous, settings.open3d_max_corr_m, np.eye(4), estimation, criteria
        )
        # transformation maps the current frame into the previous one: T_prev_current.
        poses.append(poses[-1] @ np.asarray(result.transformation))
        previous = current
    seconds = time.perf_counter() - start
    return MethodRun(Trajectory(stamps_ns, np.stack(poses)), seconds)


def run_ropnet(
    bag_path: Path,
    truth_path: Path,
    output: Path,
    checkpoint: str,
    parameters: dict[str, Any] | None = None,
) -> tuple[MethodRun, dict[str, Any]]:
    """``ropnet_ros.replay.replay`` with the node's defaults, ``checkpoint`` and the node
    ``parameters`` given (dotted names, e.g. ``registration.refine_starts``).

    Returns:
        The replayed trajectory (``seconds``: the replay's wall time) and its summary.json.

    Raises:
        CheckpointError: the checkpoint cannot be loaded.
    """
    from ropnet_ros.replay import replay

    summary = replay(
        bag_path,
        output,
        parameters={**(parameters or {}), 'checkpoint': checkpoint},
        ground_truth=truth_path,
        overwrite=True,
    )
    trajectory = read_tum(summary.files['trajectory'])
    return MethodRun(trajectory, summary.wall_time_s), asdict(summary)


# ---------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------


def score(estimate: Trajectory, truth: Trajectory) -> dict[str, Any]:
    """ATE / RPE (delta 1 frame) of ``estimate`` with :mod:`ropnet_ros.trajectory`."""
    index_estimate, index_truth = associate(estimate, truth)
    if len(index_estimate) < 2:
        raise InputError(f'only {len(index_estimate)} poses matched the ground truth')
    matched, reference = estimate.subset(index_estimate), truth.subset(index_truth)
    ate = absolute_trajectory_error(matched, reference)
    rpe = relative_pose_error(matched, reference)
    return {
        'matched_frames': len(index_estimate),
        'ate_m': asdict(ate.stats),
        'rpe_translation_m': asdict(rpe.translation),
        'rpe_rotation_deg': asdict(rpe.rotation),
    }


def score_evo(estimate: Trajectory, truth: Trajectory) -> dict[str, float]:
    """The same RMSEs with ``evo`` (SE(3) Umeyama alignment, RPE over consecutive frames).

    Raises:
        ImportError: evo is missing or broken.
    """
    import copy

    metrics = import_module('evo.core.metrics')
    evo_trajectory = import_module('evo.core.trajectory')
    index_estimate, index_truth = associate(estimate, truth)

    def evo_poses(trajectory: Trajectory, indices: np.ndarray) -> Any:
        return evo_trajectory.PoseTrajectory3D(
            poses_se3=list(trajectory.poses[indices]),
            timestamps=trajectory.stamps_ns[indices] * 1e-9,
        )

    est, ref = evo_poses(estimate, index_estimate), evo_poses(truth, index_truth)
    aligned = copy.deepcopy(est)
    aligned.align(ref, correct_scale=False)
    rmse = metrics.StatisticsType.rmse
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, aligned))
    figures = {'ate_rmse_m': float(ape.get_statistic(rmse))}
    for key, relation in (
        ('rpe_translation_rmse_m', metrics.PoseRelation.translation_part),
        ('rpe_rotation_rmse_deg', metrics.PoseRelation.rotation_angle_deg),
    ):
        rpe = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((ref, est))
        figures[key] = float(rpe.get_statistic(rmse))
    return figures


def evaluate(name: str, run: MethodRun, truth: Trajectory, frames: int) -> dict[str, Any]:
    """The row of one method: metrics, evo cross-check, frames/s."""
    row: dict[str, Any] = {
        'method': name,
        'available': True,
        'frames': frames,
        'seconds': run.seconds,
        'frames_per_s': frames / run.seconds if run.seconds > 0 else None,
    }
    row.update(score(run.trajectory, truth))
    try:
        row['evo'] = score_evo(run.trajectory, truth)
    except ImportError as err:
        row['evo'] = {'error': str(err)}
    return row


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
    stamps_ns, clouds = read_frames(simulation.bag_path)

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
        ('kiss_icp', lambda: run_kiss_icp(stamps_ns, clouds, settings, threads)),
        ('open3d_icp', lambda: run_open3d_icp(stamps_ns, clouds, settings)),
    )
    for name, runner in baselines:
        try:
            run = runner()
        except ImportError as err:
            report['rows'].append({'method': name, 'available': False, 'error': str(err)})
            continue
        write_tum(output / f'{name}.tum', run.trajectory)
        report['rows'].append(evaluate(name, run, truth, len(clouds)))
    return report


def number(value: float | None, digits: int = 4) -> str:
    """``value`` with ``digits`` significant digits; '-' for None."""
    return '-' if value is None else f'{value:.{digits}g}'


def table_lines(report: dict[str, Any]) -> list[str]:
    """Markdown table of one scene."""
    title = (
        f'### {report["scene"]} ({report["frames"]} frames, '
        f'{report["points_per_frame"]:.0f} points per frame)'
    )
    header = (
        '| method | ATE RMSE (m) | RPE trans RMSE (m) | RPE rot RMSE (deg) | frames/s | '
        'evo ATE / RPE t / RPE r |'
    )
    lines = [title, '', header, '|---|---|---|---|---|---|']
    for row in report['rows']:
        label = LABELS[row['method']]
        if not row['available']:
            error = str(row['error']).replace('|', '/')
            lines.append(f'| {label} | unavailable: {error} | | | | |')
            continue
        evo = row.get('evo', {})
        evo_text = (
            f'{number(evo["ate_rmse_m"])} / {number(evo["rpe_translation_rmse_m"])} / '
            f'{number(evo["rpe_rotation_rmse_deg"])}'
            if 'ate_rmse_m' in evo
            else 'evo unavailable'
        )
        lines.append(
            f'| {label} | {number(row["ate_m"]["rmse"])} | '
            f'{number(row["rpe_translation_m"]["rmse"])} | '
            f'{number(row["rpe_rotation_deg"]["rmse"])} | {number(row["frames_per_s"], 3)} | '
            f'{evo_text} |'
        )
    ropnet = next((r for r in report['rows'] if r['method'] == 'ropnet' and r['available']), None)
    if ropnet is not None:
        note = (
            f'ROPNet: {ropnet["registered"]} registered, {ropnet["invalid"]} invalid, '
            f'{ropnet["reinitialisations"]} re-initialisations; latency median '
            f'{number(1e3 * (ropnet["latency_s"]["median"] or 0.0))} ms.'
        )
        lines += ['', note]
    return lines


def markdown(results: dict[str, Any]) -> str:
    """The whole report as markdown."""
    changed = ', '.join(f'{k}={v}' for k, v in results.get('parameters', {}).items())
    intro = (
        f'Checkpoint: {results["checkpoint"]}; node parameters: '
        f'{changed or "defaults"}; {results["threads"]} thread(s) per method; '
        f'load average {results["load_average_start"]:.1f} on {results["cpus"]} CPUs. '
        'ATE after SE(3) Umeyama alignment; RPE over consecutive frames. Frames/s: ROPNet '
        'the replay (read, register, write the output bag), the baselines their per-frame '
        'calls.'
    )
    lines = ['## Odometry on the simulated scenes', '', intro, '']
    for report in results['scenes']:
        lines += table_lines(report) + ['']
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns 0, or 1 on an error."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--output', type=Path, required=True, help='output folder')
    parser.add_argument('--scenes', default='turntable,street', help='comma list of scenes')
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
    parser.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='NAME=VALUE',
        help='a register_node parameter for the ROPNet replay, e.g. '
        'registration.refine_starts=0 (repeatable; YAML values)',
    )
    parser.add_argument('--json', type=Path, help='JSON report (default: OUTPUT/results.json)')
    parser.add_argument('--overwrite', action='store_true', help='reuse an existing --output')
    args = parser.parse_args(argv)
    scenes = [s for s in args.scenes.split(',') if s]
    unknown = sorted(set(scenes) - set(SCENE_SETTINGS))
    if unknown or not scenes:
        parser.error(f'--scenes: unknown {unknown}; choose from {sorted(SCENE_SETTINGS)}')
    if args.frames < 2 or args.threads < 1:
        parser.error('--frames must be >= 2 and --threads >= 1')
    if args.output.exists() and not args.overwrite:
        parser.error(f'{args.output} exists; pass --overwrite to reuse it')
    parameters = parse_overrides(parser, '--param', args.param)
    # Before open3d is imported: its OpenMP pool reads this once.
    os.environ['OMP_NUM_THREADS'] = str(args.threads)
    import torch

    torch.set_num_threads(args.threads)

    results: dict[str, Any] = {
        'checkpoint': args.checkpoint or 'packaged default',
        'parameters': parameters,
        'threads': args.threads,
        'frames': args.frames,
        'seed': args.seed,
        'cpus': os.cpu_count(),
        'load_average_start': os.getloadavg()[0],
        'platform': platform.platform(),
        'scenes': [],
    }
    try:
        for scene in scenes:
            print(
                f'{scene}: simulating {args.frames} frames and running the odometries', flush=True
            )
            report = bench_scene(
                scene,
                args.output / scene,
                args.frames,
                args.seed,
                args.checkpoint,
                args.threads,
                parameters,
            )
            results['scenes'].append(report)
            print('\n'.join(table_lines(report)) + '\n', flush=True)
    except RopnetError as err:
        print(f'bench_odometry: error: {err}', file=sys.stderr)
        return 1
    results['load_average_end'] = os.getloadavg()[0]
    json_path = args.json or args.output / 'results.json'
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(results, indent=2) + '\n', encoding='utf-8')
    (args.output / 'results.md').write_text(markdown(results) + '\n', encoding='utf-8')
    print(f'results written to {json_path} and {args.output / "results.md"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
