"""The odometries ``bench_odometry.py`` compares, each run on the frames of a bag: the node's
tracker in memory, the replay (``ropnet-replay``), KISS-ICP, Open3D point-to-plane ICP and
small_gicp frame to frame, with the lengths of the classical ones per scene; and the clouds of
a bag as they are read (``bench_lidar.py`` reads recorded sweeps with it too).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from ropnet_core.errors import DatasetError
from ropnet_ros.trajectory import Trajectory, read_tum

SMALL_GICP_TYPES = {'small_gicp_plane': 'PLANE_ICP', 'small_gicp_gicp': 'GICP'}
SMALL_GICP_VOXEL_M = 0.25
SMALL_GICP_NEIGHBOURS = 10
SMALL_GICP_MAX_CORR_M = 1.0
SMALL_GICP_MAX_ITERS = 20
POINTS_TOPIC = '/points'
TIME_FIELD = 't'


@dataclass(frozen=True)
class BaselineSettings:
    """Lengths (m) of the classical odometries on one scene (see ``bench_odometry.py``)."""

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
    """small_gicp frame to frame (see ``bench_odometry.py``), each sweep's preprocessing
    and ``align`` call timed together; the first sweep's pose is the identity.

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
