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
import dataclasses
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
LABELS = {
    'ropnet_tracker': 'ROPNet (tracker, in memory)',
    'ropnet': 'ROPNet (replay)',
    'kiss_icp': 'KISS-ICP',
    'kiss_icp_at_stamps': 'KISS-ICP at the stamps',
    'open3d_icp': 'Open3D p2plane ICP',
    'small_gicp_plane': 'small_gicp p2plane ICP, frame to frame',
    'small_gicp_gicp': 'small_gicp GICP, frame to frame',
}
SMALL_GICP_TYPES = {'small_gicp_plane': 'PLANE_ICP', 'small_gicp_gicp': 'GICP'}
SMALL_GICP_VOXEL_M = 0.25
SMALL_GICP_NEIGHBOURS = 10
SMALL_GICP_MAX_CORR_M = 1.0
SMALL_GICP_MAX_ITERS = 20
POINTS_TOPIC = '/points'
TIME_FIELD = 't'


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
    frame_seconds: tuple[float, ...] = ()


@dataclass(frozen=True)
class BagFrames:
    """The clouds of a bag.

    Attributes:
        stamps_ns: (F,) int64 header stamps.
        points: [(N, 3) float64 points (m)] * F, in the sensor frame.
        times_s: [(N,) float64 time of each point after the stamp (s)] * F, from the ``t``
            field (ns); None when the clouds have no such field.
    """

    stamps_ns: np.ndarray
    points: list[np.ndarray]
    times_s: list[np.ndarray] | None


# ---------------------------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------------------------


def read_frames(bag_path: Path, topic: str = POINTS_TOPIC) -> BagFrames:
    """The clouds of ``topic`` in a rosbag2, with their per-point times when they have a ``t``
    field (ns after the stamp, as the simulator and Ouster drivers write it).

    Raises:
        DatasetError: the bag cannot be read or has no message on ``topic``.
    """
    from rosbags.rosbag2 import Reader, ReaderError
    from rosbags.typesys import Stores, get_typestore

    from ropnet_ros.messages import stamp_to_ns
    from ropnet_ros.pointcloud2 import cloud_to_xyz, field_names

    typestore = get_typestore(Stores.ROS2_JAZZY)
    stamps: list[int] = []
    frames: list[np.ndarray] = []
    times: list[np.ndarray] = []
    try:
        with Reader(bag_path) as reader:
            connections = [c for c in reader.connections if c.topic == topic]
            for connection, _, data in reader.messages(connections=connections):
                msg = typestore.deserialize_cdr(data, connection.msgtype)
                extra = (TIME_FIELD,) if TIME_FIELD in field_names(msg) else ()
                cloud = cloud_to_xyz(msg, dtype=np.float64, extra=extra)
                stamps.append(stamp_to_ns(msg.header.stamp))
                frames.append(cloud.points)
                if extra:
                    times.append(cloud.extra[TIME_FIELD].astype(np.float64) * 1e-9)
    except (ReaderError, OSError) as err:
        raise DatasetError(f'cannot read {bag_path}: {err}') from err
    if not frames:
        raise DatasetError(f'{bag_path} has no message on {topic}')
    per_point = times if len(times) == len(frames) else None
    return BagFrames(np.asarray(stamps, dtype=np.int64), frames, per_point)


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


def kiss_icp_config(settings: BaselineSettings | None, threads: int, deskew: bool) -> Any:
    """KISS-ICP's config: its defaults (``settings`` None: range 0-100 m, voxel max_range / 100)
    or the scene's lengths; deskewing as given.

    Raises:
        ImportError: kiss-icp is missing or broken.
    """
    kiss_config = import_module('kiss_icp.config')
    if settings is None:
        config = kiss_config.load_config(None)
    else:
        config = kiss_config.KISSConfig()
        config.data.min_range = settings.kiss_min_range_m
        config.data.max_range = settings.kiss_max_range_m
        config.mapping.voxel_size = settings.kiss_voxel_size_m
        config.adaptive_threshold.initial_threshold = settings.kiss_initial_threshold_m
        config.adaptive_threshold.min_motion_th = settings.kiss_min_motion_m
    config.data.deskew = deskew
    config.registration.max_num_threads = threads
    return config


def run_kiss_icp(frames: BagFrames, settings: BaselineSettings | None, threads: int) -> MethodRun:
    """KISS-ICP's Python pipeline on the frames (pose of the first frame: identity), each
    ``register_frame`` call timed.

    With per-point times KISS-ICP deskews: it normalises a sweep's times to [0, 1] and moves
    every point to the instant 1, that of the sweep's latest point, so each pose is stamped
    with that instant (``stamp + max(times)``); without, it is stamped with the header stamp.

    Raises:
        ImportError: kiss-icp is missing or broken.
    """
    kiss = import_module('kiss_icp.kiss_icp')
    deskew = frames.times_s is not None
    odometry = kiss.KissICP(kiss_icp_config(settings, threads, deskew))
    poses, seconds, instants = [], [], []
    for index, points in enumerate(frames.points):
        times = frames.times_s[index] if frames.times_s is not None else np.zeros(len(points))
        start = time.perf_counter()
        odometry.register_frame(points, times)
        seconds.append(time.perf_counter() - start)
        poses.append(np.array(odometry.last_pose, dtype=np.float64))
        offset_ns = round(float(times.max()) * 1e9) if deskew else 0
        instants.append(int(frames.stamps_ns[index]) + offset_ns)
    trajectory = Trajectory(np.asarray(instants, dtype=np.int64), np.stack(poses))
    return MethodRun(trajectory, float(sum(seconds)), tuple(seconds))


def run_tracker(frames: BagFrames, parameters: dict[str, Any]) -> tuple[MethodRun, dict[str, Any]]:
    """The node's tracker on the frames in memory, built from the node ``parameters`` as the
    node and ``ropnet-replay`` build it (the network loaded before the timing); each
    ``process`` call timed. Poses refer to the header stamps.

    Returns:
        The run and the tracker's counts (frames the network and the map registered) and the
        local map's backend.
    """
    from ropnet_ros.odometry import FrameTracker
    from ropnet_ros.params import build_registrar, tracker_config
    from ropnet_ros.replay import load_parameters

    settings = load_parameters(parameters)
    tracker = FrameTracker(build_registrar(settings), tracker_config(settings))
    poses, seconds = [], []
    for index, points in enumerate(frames.points):
        times = None if frames.times_s is None else frames.times_s[index]
        start = time.perf_counter()
        result = tracker.process(points, int(frames.stamps_ns[index]), times)
        seconds.append(time.perf_counter() - start)
        poses.append(np.asarray(result.T_odom_current, dtype=np.float64))
    counts = {
        'network_frames': int(tracker.num_frame_registrations),
        'map_frames': int(tracker.num_map_registrations),
        'map_backend': tracker.local_map.backend if tracker.local_map is not None else '',
    }
    run = MethodRun(Trajectory(frames.stamps_ns, np.stack(poses)), float(sum(seconds)))
    return dataclasses.replace(run, frame_seconds=tuple(seconds)), counts


def run_open3d_icp(frames: BagFrames, settings: BaselineSettings) -> MethodRun:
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
    previous = downsampled(frames.points[0])
    poses = [np.eye(4)]
    for points in frames.points[1:]:
        current = downsampled(points)
        result = registration.registration_icp(
            current, previous, settings.open3d_max_corr_m, np.eye(4), estimation, criteria
        )
        # transformation maps the current frame into the previous one: T_prev_current.
        poses.append(poses[-1] @ np.asarray(result.transformation))
        previous = current
    seconds = time.perf_counter() - start
    return MethodRun(Trajectory(frames.stamps_ns, np.stack(poses)), seconds)


def run_small_gicp(frames: BagFrames, registration_type: str, threads: int) -> MethodRun:
    """small_gicp frame to frame (see the module docstring), each sweep's preprocessing and
    ``align`` call timed together; the first sweep's pose is the identity.

    Raises:
        ImportError: small_gicp is missing or broken.
    """
    small_gicp = import_module('small_gicp')

    def preprocess(points: np.ndarray) -> Any:
        return small_gicp.preprocess_points(
            np.ascontiguousarray(points, dtype=np.float64),
            downsampling_resolution=SMALL_GICP_VOXEL_M,
            num_neighbors=SMALL_GICP_NEIGHBOURS,
            num_threads=threads,
        )

    poses, seconds = [np.eye(4)], []
    start = time.perf_counter()
    previous, previous_tree = preprocess(frames.points[0])
    seconds.append(time.perf_counter() - start)
    T_last_current = np.eye(4)
    for points in frames.points[1:]:
        start = time.perf_counter()
        current, current_tree = preprocess(points)
        result = small_gicp.align(
            previous,
            current,
            previous_tree,
            init_T_target_source=T_last_current,
            registration_type=registration_type,
            max_correspondence_distance=SMALL_GICP_MAX_CORR_M,
            num_threads=threads,
            max_iterations=SMALL_GICP_MAX_ITERS,
        )
        seconds.append(time.perf_counter() - start)
        # T_target_source maps the current sweep into the previous one: T_last_current.
        T_last_current = np.asarray(result.T_target_source, dtype=np.float64)
        poses.append(poses[-1] @ T_last_current)
        previous, previous_tree = current, current_tree
    trajectory = Trajectory(frames.stamps_ns, np.stack(poses))
    return MethodRun(trajectory, float(sum(seconds)), tuple(seconds))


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


def frame_times(run: MethodRun) -> dict[str, float]:
    """Median, p95 and max of the per-frame times (ms), the first frame left out."""
    ms = 1e3 * np.asarray(run.frame_seconds[1:])
    return {
        'median_ms': float(np.median(ms)),
        'p95_ms': float(np.percentile(ms, 95)),
        'max_ms': float(ms.max()),
    }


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


def bench_rolling_shutter(
    output: Path, args: argparse.Namespace, parameters: dict[str, Any]
) -> dict[str, Any]:
    """The rolling-shutter street: simulate, alternate the tracker and KISS-ICP for
    ``args.rounds`` rounds, then the replay and Open3D ICP; returns the scene's report."""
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
    report: dict[str, Any] = {
        'scene': f'street, rolling shutter, {args.rate_hz:g} Hz',
        'frames': simulation.num_frames,
        'points_per_frame': simulation.num_points / max(simulation.num_frames, 1),
        'rounds': [],
    }
    for index in range(args.rounds):
        row, ours, kiss, counts, peers = timing_round(frames, parameters, args.threads)
        report['rounds'].append(row)
        print(f'round {index}: {json.dumps(row)}', flush=True)
        if index == 0:
            report['rows'] = rolling_shutter_rows(
                frames, truth, scenario.pose_at, (ours, kiss), peers
            )
            report['rows'][0].update(counts)
            write_tum(output / 'ropnet_tracker.tum', ours.trajectory)
            write_tum(output / 'kiss_icp.tum', kiss.trajectory)
            for name, run in peers.items():
                write_tum(output / f'{name}.tum', run.trajectory)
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


def timing_lines(report: dict[str, Any]) -> list[str]:
    """Markdown table of the per-sweep times of the rounds (rolling-shutter mode)."""
    rounds = report.get('rounds', [])
    peers = [name for name in SMALL_GICP_TYPES if rounds and name in rounds[0]]
    header = (
        '| round | ROPNet tracker median / p95 (ms) | KISS-ICP median / p95 (ms) | '
        + ''.join(f'{LABELS[name]} median / p95 (ms) | ' for name in peers)
        + 'ROPNet / KISS-ICP median / p95 | load average |'
    )
    lines = [header, '|---|---|---|' + '---|' * len(peers) + '---|---|']
    for index, row in enumerate(rounds):
        cells = [row['ropnet_tracker'], row['kiss_icp'], *(row[name] for name in peers)]
        times = ''.join(f'{c["median_ms"]:.1f} / {c["p95_ms"]:.1f} | ' for c in cells)
        lines.append(
            f'| {index} | {times}'
            f'{row["ratio_median"]:.2f} / {row["ratio_p95"]:.2f} | '
            f'{row["load_average_start"]:.1f}-{row["load_average_end"]:.1f} |'
        )
    return lines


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
    if report.get('rounds'):
        lines += ['', *timing_lines(report)]
    elif ropnet is not None:
        note = (
            f'ROPNet: {ropnet["registered"]} registered, {ropnet["invalid"]} invalid, '
            f'{ropnet["reinitialisations"]} re-initialisations; latency median '
            f'{number(1e3 * (ropnet["latency_s"]["median"] or 0.0))} ms.'
        )
        lines += ['', note]
    return lines


def markdown(results: dict[str, Any]) -> str:
    """The whole report as markdown."""
    changed = ', '.join(f'{k}={v}' for k, v in results.get('overrides', {}).items())
    params = results.get('params_file') or 'defaults'
    intro = (
        f'Checkpoint: {results["checkpoint"]}; node parameters: {params}'
        f'{", " + changed if changed else ""}; {results["threads"]} thread(s) per method '
        f'(OMP_WAIT_POLICY {results.get("omp_wait_policy")}), CPU '
        f'{results.get("cpu_capability")}; load average {results["load_average_start"]:.1f} '
        f'on {results["cpus"]} CPUs. '
        'ATE after SE(3) Umeyama alignment; RPE over consecutive frames. Frames/s: ROPNet '
        'the replay (read, register, write the output bag), the baselines their per-frame '
        'calls.'
    )
    lines = ['## Odometry on the simulated scenes', '', intro, '']
    for report in results['scenes']:
        lines += table_lines(report) + ['']
    return '\n'.join(lines)


def parse_args(argv: Sequence[str] | None) -> tuple[argparse.Namespace, dict[str, Any]]:
    """The command line and the node parameters of the ROPNet runs (``--params``, ``--param``)."""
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


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns 0, or 1 on an error."""
    args, parameters = parse_args(argv)
    # Before torch and open3d are imported: their OpenMP runtimes read these once.
    os.environ['OMP_NUM_THREADS'] = str(args.threads)
    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
    import torch

    torch.set_num_threads(args.threads)
    results: dict[str, Any] = {
        'checkpoint': args.checkpoint or 'packaged default',
        'overrides': args.overrides,
        'params_file': args.params,
        'threads': args.threads,
        'omp_wait_policy': os.environ['OMP_WAIT_POLICY'],
        'cpu_capability': torch.backends.cpu.get_cpu_capability(),
        'frames': args.frames,
        'seed': args.seed,
        'cpus': os.cpu_count(),
        'load_average_start': os.getloadavg()[0],
        'uptime_start': machine_load(),
        'platform': platform.platform(),
        'scenes': [],
    }
    print(f'{results["cpu_capability"]}, {args.threads} thread(s); {results["uptime_start"]}')
    try:
        for scene in args.scene_list:
            print(
                f'{scene}: simulating {args.frames} frames and running the odometries', flush=True
            )
            if args.rolling_shutter:
                report = bench_rolling_shutter(args.output / scene, args, parameters)
            else:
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
    results['uptime_end'] = machine_load()
    print(results['uptime_end'])
    json_path = args.json or args.output / 'results.json'
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(results, indent=2) + '\n', encoding='utf-8')
    (args.output / 'results.md').write_text(markdown(results) + '\n', encoding='utf-8')
    print(f'results written to {json_path} and {args.output / "results.md"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
