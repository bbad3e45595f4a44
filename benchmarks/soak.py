"""Soak test of ``register_node``: memory stays bounded, latency does not drift, faults recover.

Two modes.

**Frame count** (default): runs ``--frames`` (default 10,000) sensor frames of a moving scene
through :meth:`ropnet_ros.register_node.RegisterNode.process_cloud` (in-process,
``threaded=False``, on a private rclpy context; every output is really published), with a
malformed message every ``--malformed-every`` frames and ``/diagnostics`` every 10 frames, as a
node would see them.

The registrar is :class:`CentroidRegistrar`, a cheap deterministic stand-in (centroid
difference, fitness from a k-d tree query) so that the soak measures the node, not the network.
A fresh message is built for every frame, as a subscription delivers one.

Reported (and written as JSON with ``--output``):
    * RSS after the warm-up frames and at the end, the growth (MiB), the largest RSS, the RSS
      once glibc's ``malloc_trim`` returned free heap pages, and (``--trace-python``) the
      Python heap growth measured by tracemalloc;
    * live Python objects after the warm-up and at the end;
    * callback latency (ms): median and p95 of the first and of the last 1,000 frames after
      the warm-up, their ratio, and the least-squares slope over the whole run.

    nice -n 19 env OMP_NUM_THREADS=1 python benchmarks/soak.py [--frames 10000] [--points 2000]
        [--output soak.json]

**Real time** (``--duration-min``): simulated LiDAR sweeps of the simulator's street (``--sweeps``
of them, played forwards and backwards so that the motion never jumps) are published at
``--rate-hz`` on the node's ``points`` topic and go through its subscription, its keep-newest
slot and its worker thread, as on a robot (``threaded=True``, the node's default parameters).
``--registrar network`` (the default in this mode) builds the node's own Registrar with the
packaged weights; ``--registrar centroid`` injects the stand-in. A frame that arrives while the
worker is busy replaces the waiting one: those are counted as dropped. Latency is from
``publish`` to the odometry's arrival at a probe subscriber. Reported: RSS after the warm-up and
at the end (sampled every 10 s with the 1-minute load average), p95 and median latency of the
first and the last ``--window-min`` minutes after the warm-up and their ratio (and of every
minute, to tell a drift from the machine's load), frames published, received, processed and
dropped, errors logged and exceptions. Then the faults, one after the other, each
published when the worker is idle (so that the keep-newest slot cannot drop it) and followed by
good sweeps at ``--rate-hz`` until one registers: non-finite points in a sweep, a sweep with no
finite point, an empty cloud, a sweep with every point at the origin, the stamp and the scene
going back to the first sweep (a bag looping), a ``frame_id`` change, a field layout change
(float64 coordinates behind a ``ring`` field) and a second node started with a damaged
checkpoint (once as the node starts by default, then with ``registrar_retry_s``, the damaged file
replaced by the packaged weights while it runs). For each: the warnings and errors logged, the
diagnostics status after it, and how many good sweeps and seconds until one registered again.

    nice -n 5 python benchmarks/soak.py --duration-min 30 --rate-hz 10 --registrar network
        [--warmup-min 2] [--window-min 5] [--sweeps 60] [--output soak_network.json]
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import ctypes.util
import dataclasses
import gc
import json
import os
import resource
import sys
import threading
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rclpy.context import Context
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from ropnet_ros.pointcloud2 import to_ros_msg
from ropnet_ros.register_node import RegisterNode

WINDOW = 1000
"""Frames compared at the start and at the end."""


@dataclass
class PreparedFrame:
    """A frame as the stand-in registrar keeps it."""

    points: np.ndarray
    """(S, 3) the fixed subsample (m)."""
    centroid: np.ndarray
    tree: cKDTree
    num_input: int
    """Points of the cloud given to ``prepare``."""


@dataclass
class CentroidRegistration:
    """The fields the node reads from a registration."""

    T_target_source: np.ndarray
    overlap_score: np.ndarray
    representative_idx: np.ndarray
    fitness: float
    inlier_rmse: float
    timings_s: dict[str, float]
    valid: bool = True
    reason: str = ''


class CentroidRegistrar:
    """Translation between centroids; fitness: source points within ``inlier_m`` of the target.

    Args:
        inlier_m: inlier distance (m).
        max_points: points kept per frame (a fixed subsample).
    """

    def __init__(self, inlier_m: float = 0.2, max_points: int = 512) -> None:
        self.inlier_m = inlier_m
        self.max_points = max_points

    def prepare(self, cloud: np.ndarray) -> PreparedFrame:
        points = np.asarray(cloud, dtype=np.float64)[:, :3]
        if points.shape[0] < 8:
            from ropnet_core.errors import InputError

            raise InputError(f'too few points: {points.shape[0]}')
        step = max(1, points.shape[0] // self.max_points)
        kept = points[::step]
        return PreparedFrame(
            points=kept,
            centroid=points.mean(axis=0),
            tree=cKDTree(kept),
            num_input=points.shape[0],
        )

    def register(self, source: PreparedFrame, target: PreparedFrame) -> CentroidRegistration:
        start = time.perf_counter()
        T = np.eye(4)
        T[:3, 3] = target.centroid - source.centroid
        dist, _ = target.tree.query(source.points + T[:3, 3], distance_upper_bound=self.inlier_m)
        inliers = np.isfinite(dist)
        fitness = float(inliers.mean())
        rmse = float(np.sqrt(np.mean(dist[inliers] ** 2))) if inliers.any() else float('inf')
        num_input = source.num_input
        return CentroidRegistration(
            T_target_source=T,
            overlap_score=np.full(num_input, fitness, np.float32),
            representative_idx=np.arange(min(32, num_input)),
            fitness=fitness,
            inlier_rmse=rmse,
            timings_s={'register': time.perf_counter() - start},
        )


def rss_mib() -> float:
    """Resident set size of this process now (MiB), from /proc/self/statm."""
    pages = int(Path('/proc/self/statm').read_text().split()[1])
    return pages * os.sysconf('SC_PAGE_SIZE') / 2**20


def trimmed_rss_mib() -> float | None:
    """RSS after glibc's ``malloc_trim(0)`` returned the free heap to the system (MiB); None
    without glibc. What the trim releases was free memory kept by the allocator, not a leak."""
    name = ctypes.util.find_library('c')
    try:
        libc = ctypes.CDLL(name or 'libc.so.6')
        libc.malloc_trim(0)
    except (OSError, AttributeError):
        return None
    return rss_mib()


def scene(num_points: int, seed: int = 0) -> np.ndarray:
    """(N, 3) points of a room-sized box with two inner blocks (m)."""
    rng = np.random.default_rng(seed)
    n = num_points // 4
    floor = np.c_[rng.uniform(-8, 8, n), rng.uniform(-6, 6, n), np.full(n, -1.0)]
    wall = np.c_[np.full(n, 8.0), rng.uniform(-6, 6, n), rng.uniform(-1, 2, n)]
    side = np.c_[rng.uniform(-8, 8, n), np.full(n, 6.0), rng.uniform(-1, 2, n)]
    block = rng.uniform([1, -2, -1], [3, 0, 1], (num_points - 3 * n, 3))
    return np.vstack([floor, wall, side, block])


def frame_message(points: np.ndarray, index: int, rng: np.random.Generator) -> PointCloud2:
    """The scene seen from pose ``index`` of a slow loop, with 5 mm noise, as a message."""
    angle = 2 * np.pi * index / 500
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('z', 10 * np.sin(angle), degrees=True).as_matrix()
    T[:3, 3] = [np.cos(angle), np.sin(angle), 0.0]
    local = (points - T[:3, 3]) @ T[:3, :3] + rng.normal(0, 0.005, points.shape)
    cloud = np.zeros(
        len(local), dtype=[('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('intensity', 'f4')]
    )
    cloud['x'], cloud['y'], cloud['z'] = local.T
    cloud['intensity'] = rng.random(len(local))
    header = Header(frame_id='lidar')
    header.stamp.sec, header.stamp.nanosec = divmod(10**18 + index * 10**8, 10**9)
    return to_ros_msg(cloud, header, PointCloud2, PointField)


def malformed_message(index: int) -> PointCloud2:
    """A message whose data is shorter than it declares."""
    msg = PointCloud2(
        height=1,
        width=100,
        point_step=12,
        row_step=1200,
        fields=[
            PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate('xyz')
        ],
        data=bytes(600),
    )
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(10**18 + index * 10**8, 10**9)
    return msg


def window_stats(latencies_ms: np.ndarray) -> dict[str, float]:
    return {
        'median_ms': float(np.median(latencies_ms)),
        'p95_ms': float(np.percentile(latencies_ms, 95)),
        'mean_ms': float(latencies_ms.mean()),
    }


def soak(
    frames: int, num_points: int, malformed_every: int, warmup: int, trace_python: bool = False
) -> dict[str, Any]:
    """Run the soak; returns the figures (see the module docstring).

    Args:
        frames: messages to process.
        num_points: points per frame.
        malformed_every: every N-th message is malformed (0: never).
        warmup: frames before the baselines.
        trace_python: also measure the Python heap with tracemalloc (slower).
    """
    if frames < warmup + 2 * WINDOW:
        raise SystemExit(f'--frames must be at least warm-up + {2 * WINDOW}')
    context = Context()
    rclpy.init(context=context, domain_id=150 + os.getpid() % 50)
    node = RegisterNode(CentroidRegistrar(), threaded=False, context=context, namespace='/soak')
    rng = np.random.default_rng(0)
    points = scene(num_points)
    # Preallocated: a growing list of floats would itself add 32 bytes per frame to the RSS.
    latencies = np.empty(frames)
    statuses: dict[str, int] = {}
    rss: list[tuple[int, float]] = []
    start_rss = start_objects = 0.0
    start = time.perf_counter()
    try:
        for index in range(frames):
            if malformed_every and index % malformed_every == malformed_every - 1:
                msg = malformed_message(index)
            else:
                msg = frame_message(points, index, rng)
            tick = time.perf_counter()
            result = node.process_cloud(msg)
            latencies[index] = time.perf_counter() - tick
            status = 'refused' if result is None else result.status.value
            statuses[status] = statuses.get(status, 0) + 1
            if index % 10 == 0:
                node.publish_diagnostics()
            if index == warmup - 1:
                gc.collect()
                start_rss, start_objects = rss_mib(), len(gc.get_objects())
                if trace_python:
                    tracemalloc.start()
            if index % 250 == 0 or index == frames - 1:
                rss.append((index, rss_mib()))
        gc.collect()
        end_rss, end_objects = rss_mib(), len(gc.get_objects())
        python_heap_growth = tracemalloc.get_traced_memory()[0] / 2**20 if trace_python else None
        tracemalloc.stop()
        trimmed = trimmed_rss_mib()
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    wall_s = time.perf_counter() - start
    latency_ms = latencies * 1e3
    first = window_stats(latency_ms[warmup : warmup + WINDOW])
    last = window_stats(latency_ms[-WINDOW:])
    slope = np.polyfit(np.arange(frames - warmup), latency_ms[warmup:], 1)[0]
    return {
        'frames': frames,
        'points_per_frame': num_points,
        'warmup_frames': warmup,
        'malformed_every': malformed_every,
        'statuses': statuses,
        'registrar': 'CentroidRegistrar (centroid difference, k-d tree fitness)',
        'wall_s': wall_s,
        'rss_mib': {
            'after_warmup': start_rss,
            'end': end_rss,
            'growth': end_rss - start_rss,
            'max_during_run': max(r for _, r in rss),
            'end_after_malloc_trim': trimmed,
            'python_heap_growth': python_heap_growth,
            'peak_maxrss': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        },
        'rss_trace_mib': rss,
        'python_objects': {'after_warmup': start_objects, 'end': end_objects},
        'latency': {
            'first_window': first,
            'last_window': last,
            'median_ratio_last_first': last['median_ms'] / first['median_ms'],
            'slope_ms_per_1000_frames': float(slope * 1000),
        },
        'node_stats': {
            'received': node.stats.received,
            'processed': node.stats.processed,
            'malformed': node.stats.malformed,
            'rejected': node.stats.rejected,
            'invalid': node.stats.invalid,
        },
    }


# Real-time mode -----------------------------------------------------------------------------

RSS_PERIOD_S = 10.0
"""Seconds between RSS samples in real-time mode."""
RECOVERY_TIMEOUT_S = 60.0
"""Longest wait for a good sweep to register after a fault."""


class LogRecorder:
    """Keeps the warnings and errors a node publishes on ``/rosout`` (bounded).

    Listening is the user's view (``rqt_console``) and leaves the node's logger as it is: rclpy
    keys throttling and severity checks by the calling line, which a wrapper would share.
    """

    def __init__(self, probe: Any, node_name: str) -> None:
        from rcl_interfaces.msg import Log

        self.node_name, self.warn_level = node_name, Log.WARN
        self.names = {Log.WARN: 'warning', Log.ERROR: 'error', Log.FATAL: 'fatal'}
        self.lines: collections.deque[tuple[str, str]] = collections.deque(maxlen=2000)
        self.counts: dict[str, int] = {}
        self.emitted = 0
        """Warnings and errors so far (the index into the stream of ``lines``)."""
        probe.create_subscription(Log, '/rosout', self._on_log, 100)

    def _on_log(self, msg: Any) -> None:
        if msg.name != self.node_name or msg.level < self.warn_level:
            return
        level = self.names.get(msg.level, str(msg.level))
        self.counts[level] = self.counts.get(level, 0) + 1
        self.emitted += 1
        self.lines.append((level, msg.msg))

    def since(self, emitted: int) -> list[str]:
        """Warnings and errors logged after ``emitted`` of them had been (waits 0.3 s for the
        last ones to arrive)."""
        time.sleep(0.3)
        new = self.emitted - emitted
        if not new:
            return []
        return [f'[{level}] {message}' for level, message in list(self.lines)[-new:]]


def street_sweeps(count: int) -> list[np.ndarray]:
    """``count`` simulated sweeps of the street (float32, sensor frame, m), at 10 Hz."""
    from ropnet_ros.scenes import make_scenario
    from ropnet_ros.simulate import simulate_frames

    scenario = make_scenario('street', seed=0, duration_s=count / 10.0 + 1.0)
    return [f.points.astype(np.float32) for f in simulate_frames(scenario, count, seed=0)]


def sweep_message(
    points: np.ndarray, stamp_ns: int, frame_id: str = 'lidar', layout: str = 'xyzi'
) -> PointCloud2:
    """A fresh PointCloud2 of a sweep: ``xyzi`` (float32 x, y, z, intensity) or ``ring64``
    (uint16 ring, float64 x, y, z, float32 intensity)."""
    if layout == 'xyzi':
        dtype = [('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('intensity', 'f4')]
    else:
        dtype = [('ring', 'u2'), ('x', 'f8'), ('y', 'f8'), ('z', 'f8'), ('intensity', 'f4')]
    cloud = np.zeros(len(points), dtype=dtype)
    cloud['x'], cloud['y'], cloud['z'] = points[:, :3].T
    cloud['intensity'] = 0.5
    header = Header(frame_id=frame_id)
    header.stamp.sec, header.stamp.nanosec = divmod(int(stamp_ns), 10**9)
    return to_ros_msg(cloud, header, PointCloud2, PointField)


def status_record(status: Any) -> dict[str, Any]:
    """A DiagnosticStatus as the report keeps it."""
    values = {kv.key: kv.value for kv in status.values}
    level = status.level[0] if isinstance(status.level, bytes) else int(status.level)
    return {
        'level': ('OK', 'WARN', 'ERROR', 'STALE')[level],
        'message': status.message,
        'last fault': values.get('last fault', ''),
        'registrar': values.get('registrar', ''),
    }


class Stream:
    """Publishes sweeps on the node's topic at a rate and follows what the node makes of them.

    Args:
        node: the node under test (threaded).
        probe: a node on the same context that publishes and listens.
        sweeps: the sweeps, played forwards then backwards.
        rate_hz: publishing rate.
        capacity: frames whose publish time and latency are kept.
    """

    def __init__(
        self,
        node: RegisterNode,
        probe: Any,
        sweeps: list[np.ndarray],
        rate_hz: float,
        capacity: int,
    ) -> None:
        from geometry_msgs.msg import TransformStamped
        from nav_msgs.msg import Odometry
        from rclpy.qos import qos_profile_sensor_data

        self.node, self.sweeps, self.period_s = node, sweeps, 1.0 / rate_hz
        self.order = list(range(len(sweeps))) + list(range(len(sweeps) - 2, 0, -1))
        self.publisher = probe.create_publisher(
            PointCloud2, node.subscription.topic_name, qos_profile_sensor_data
        )
        self.base_ns = 10**18
        self.period_ns = round(1e9 / rate_hz)
        self.published_at = np.full(capacity, np.nan)
        self.latency_s = np.full(capacity, np.nan)
        self.count = 0
        """Frames published by :meth:`publish_good` (their index)."""
        self.published = 0
        self.relative = 0
        self.frame_id, self.layout = 'lidar', 'xyzi'
        self.scene_index = 0
        self.stamp_ns = self.base_ns
        probe.create_subscription(Odometry, node.odometry_pub.topic_name, self._on_odometry, 50)
        probe.create_subscription(
            TransformStamped, node.relative_pub.topic_name, self._on_relative, 50
        )

    def _on_odometry(self, msg: Any) -> None:
        index = (msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec - self.base_ns) // (
            self.period_ns
        )
        if 0 <= index < len(self.latency_s) and np.isnan(self.latency_s[index]):
            self.latency_s[index] = time.monotonic() - self.published_at[index]

    def _on_relative(self, msg: Any) -> None:
        self.relative += 1

    def next_sweep(self) -> np.ndarray:
        sweep = self.sweeps[self.order[self.scene_index % len(self.order)]]
        self.scene_index += 1
        return sweep

    def publish(self, msg: PointCloud2) -> None:
        self.publisher.publish(msg)
        self.published += 1

    def publish_good(self) -> None:
        """The next sweep, stamped one period after the last one."""
        msg = sweep_message(self.next_sweep(), self.stamp_ns, self.frame_id, self.layout)
        index = (self.stamp_ns - self.base_ns) // self.period_ns
        if 0 <= index < len(self.published_at):
            self.published_at[index] = time.monotonic()
        self.publish(msg)
        self.stamp_ns += self.period_ns
        self.count += 1

    def settled(self) -> bool:
        """Every message received has been processed, refused or dropped."""
        s = self.node.stats
        return s.processed + s.malformed + s.rejected + s.dropped == s.received

    def wait_idle(self, timeout_s: float = RECOVERY_TIMEOUT_S) -> bool:
        """Wait until every published message arrived (or none arrived for a second: lost on
        the way, best effort) and the node has dealt with all of them."""
        deadline = time.monotonic() + timeout_s
        received, since = -1, time.monotonic()
        while time.monotonic() < deadline:
            now, count = time.monotonic(), self.node.stats.received
            if count != received:
                received, since = count, now
            arrived = count == self.published or now - since > 1.0
            if arrived and self.settled():
                return True
            time.sleep(0.005)
        return False


def spin_in_thread(nodes: list[Any], context: Context) -> tuple[Any, threading.Thread]:
    """An executor spinning ``nodes`` in a daemon thread."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=context)
    for node in nodes:
        executor.add_node(node)
    thread = threading.Thread(target=executor.spin, name='soak_executor', daemon=True)
    thread.start()
    return executor, thread


def fault_messages(name: str, stream: Stream) -> list[PointCloud2]:
    """The faulty message(s) of a fault, with the stream's next stamp (advanced)."""
    stamp = stream.stamp_ns
    stream.stamp_ns += stream.period_ns
    sweep = stream.next_sweep().copy()
    if name == 'nan_inf_points':
        rng = np.random.default_rng(1)
        rows = rng.random(len(sweep))
        sweep[rows < 0.1] = np.nan
        sweep[(rows >= 0.1) & (rows < 0.15), 0] = np.inf
        sweep[(rows >= 0.15) & (rows < 0.2), 2] = -np.inf
    elif name == 'all_non_finite':
        sweep[: len(sweep) // 2] = np.nan
        sweep[len(sweep) // 2 :] = np.inf
    elif name == 'empty':
        sweep = sweep[:0]
    elif name == 'no_return':
        sweep[:] = 0.0
    elif name == 'stamp_backwards':
        # A bag looping: the first stamp and the first sweep again; the stream goes on from there.
        stream.stamp_ns, stream.scene_index = stream.base_ns - 10**9, 0
        stamp = stream.stamp_ns
        stream.stamp_ns += stream.period_ns
        sweep = stream.next_sweep()
    elif name == 'frame_id':
        stream.frame_id = 'lidar_top'
    elif name == 'field_layout':
        stream.layout = 'ring64'
    return [sweep_message(sweep, stamp, stream.frame_id, stream.layout)]


STREAM_FAULTS = (
    'nan_inf_points',
    'all_non_finite',
    'empty',
    'no_return',
    'stamp_backwards',
    'frame_id',
    'field_layout',
)


def run_fault(name: str, stream: Stream, logger: LogRecorder) -> dict[str, Any]:
    """Publish one fault when the node is idle, then good sweeps until one registers."""
    stream.wait_idle()
    emitted, relative = logger.emitted, stream.relative
    processed, rejected = stream.node.stats.processed, stream.node.stats.rejected
    for msg in fault_messages(name, stream):
        stream.publish(msg)
        stream.wait_idle()
    status = status_record(stream.node.diagnostic_status())
    fault_registered = stream.relative > relative or (
        stream.node.stats.processed > processed and stream.node.stats.last_status == 'ok'
    )
    outcome = {
        'fault': name,
        'outcome': (
            'refused'
            if stream.node.stats.rejected > rejected
            else stream.node.stats.last_status or 'nothing'
        ),
        'log': logger.since(emitted),
        'diagnostics': status,
    }
    start, good = time.monotonic(), 0
    relative = stream.relative
    while time.monotonic() - start < RECOVERY_TIMEOUT_S:
        stream.publish_good()
        good += 1
        time.sleep(stream.period_s)
        if stream.relative > relative and stream.node.stats.last_status == 'ok':
            break
    stream.wait_idle()
    outcome.update(
        {
            'fault_frame_registered': fault_registered,
            'registered_again': stream.relative > relative,
            'good_sweeps_until_registered': good,
            'seconds_until_registered': time.monotonic() - start,
            'diagnostics_after_recovery': status_record(stream.node.diagnostic_status()),
        }
    )
    return outcome


def checkpoint_fault(context: Context, sweeps: list[np.ndarray], rate_hz: float) -> dict[str, Any]:
    """A second node started with a damaged checkpoint: by default, then with a retry period;
    the file is replaced by the packaged weights while it runs."""
    import shutil
    import tempfile

    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from ropnet_core.checkpoint import default_checkpoint_path
    from ropnet_core.errors import RopnetError

    packaged = default_checkpoint_path()
    folder = Path(tempfile.mkdtemp(prefix='soak_checkpoint_'))
    path = folder / 'model.pt'
    path.write_bytes(packaged.read_bytes()[:4096])  # truncated, as an interrupted copy leaves it
    overrides = [Parameter('checkpoint', value=str(path))]
    record: dict[str, Any] = {'fault': 'checkpoint', 'file': 'the packaged weights cut to 4 KiB'}
    try:
        RegisterNode(
            context=context, namespace='/soak_default_start', parameter_overrides=overrides
        )
        record['default_start'] = 'started (unexpected)'
    except RopnetError as err:
        record['default_start'] = f'raised {type(err).__name__}: {err}'
    retry_s = 2.0
    node = RegisterNode(
        context=context,
        namespace='/soak_checkpoint',
        parameter_overrides=overrides,
        registrar_retry_s=retry_s,
    )
    probe = Node('soak_checkpoint_probe', context=context, namespace='/soak_checkpoint')
    logger = LogRecorder(probe, node.get_logger().name)
    executor, thread = spin_in_thread([node, probe], context)
    try:
        stream = Stream(node, probe, sweeps, rate_hz, capacity=1)
        deadline = time.monotonic() + 10.0
        while stream.publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        record['registrar_retry_s'] = retry_s
        record['diagnostics_at_start'] = status_record(node.diagnostic_status())
        record['start_error'] = node.stats.registrar_error
        emitted = logger.emitted
        for _ in range(3):
            stream.publish_good()
            stream.wait_idle(10.0)
            time.sleep(stream.period_s)
        record['clouds_while_unavailable'] = {
            'published': 3,
            'refused': node.stats.rejected,
            'odometry_or_relative_published': stream.relative,
        }
        record['log_while_unavailable'] = logger.since(emitted)
        shutil.copyfile(packaged, path)
        start = time.monotonic()
        emitted = logger.emitted
        while node.stats.registrar_error and time.monotonic() - start < RECOVERY_TIMEOUT_S:
            time.sleep(0.05)
        record['seconds_until_loaded'] = time.monotonic() - start
        relative, good = stream.relative, 0
        while stream.relative <= relative and time.monotonic() - start < RECOVERY_TIMEOUT_S:
            stream.publish_good()
            good += 1
            time.sleep(stream.period_s)
        stream.wait_idle()
        record.update(
            {
                'registered_again': stream.relative > relative,
                'good_sweeps_until_registered': good,
                'log_after_replacing_the_file': logger.since(emitted),
                'diagnostics_after_recovery': status_record(node.diagnostic_status()),
            }
        )
    finally:
        executor.shutdown()
        thread.join(timeout=5.0)
        probe.destroy_node()
        node.destroy_node()
        shutil.rmtree(folder, ignore_errors=True)
    return record


def latency_window(stream: Stream, since_s: float, until_s: float) -> dict[str, float]:
    """Median and p95 latency (ms) of the frames published in ``[since_s, until_s)`` after the
    first one, and how many of them produced an odometry."""
    times = stream.published_at[: stream.count] - stream.published_at[0]
    inside = (times >= since_s) & (times < until_s)
    latency = stream.latency_s[: stream.count][inside]
    measured = latency[np.isfinite(latency)] * 1e3
    if not len(measured):
        return {'frames_published': int(inside.sum()), 'frames_with_odometry': 0}
    return {
        'frames_published': int(inside.sum()),
        'frames_with_odometry': len(measured),
        'median_ms': float(np.median(measured)),
        'p95_ms': float(np.percentile(measured, 95)),
    }


def realtime_soak(
    registrar: str,
    duration_min: float,
    rate_hz: float,
    warmup_min: float,
    window_min: float,
    num_sweeps: int,
    faults: bool = True,
) -> dict[str, Any]:
    """The real-time soak (see the module docstring); returns the report."""
    import threading as threading_module

    import torch
    from rclpy.node import Node

    duration_s, warmup_s, window_s = duration_min * 60, warmup_min * 60, window_min * 60
    if duration_s < warmup_s + 2 * window_s:
        raise SystemExit('--duration-min must be at least --warmup-min + 2 * --window-min')
    exceptions: list[str] = []
    threading_module.excepthook = lambda args: exceptions.append(
        f'{args.thread.name if args.thread else "?"}: {args.exc_type.__name__}: {args.exc_value}'
    )
    sweeps = street_sweeps(num_sweeps)
    context = Context()
    rclpy.init(context=context, domain_id=150 + os.getpid() % 50)
    node = RegisterNode(
        CentroidRegistrar() if registrar == 'centroid' else None,
        threaded=True,
        context=context,
        namespace='/soak',
    )
    probe = Node('soak_probe', context=context, namespace='/soak')
    logger = LogRecorder(probe, node.get_logger().name)
    capacity = int(duration_s * rate_hz) + 10
    stream = Stream(node, probe, sweeps, rate_hz, capacity)
    executor, thread = spin_in_thread([node, probe], context)
    rss: list[tuple[float, float]] = []
    start_rss = float('nan')
    report: dict[str, Any] = {}
    try:
        deadline = time.monotonic() + 10.0
        while stream.publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        start = time.monotonic()
        next_rss = start
        while True:
            now = time.monotonic()
            elapsed = now - start
            if elapsed >= duration_s:
                break
            due = start + stream.count * stream.period_s
            if now < due:
                time.sleep(due - now)
                continue
            stream.publish_good()
            if now >= next_rss:
                rss.append((elapsed, rss_mib(), os.getloadavg()[0]))
                next_rss += RSS_PERIOD_S
            if np.isnan(start_rss) and elapsed >= warmup_s:
                gc.collect()
                start_rss = rss_mib()
        steady_published = stream.count
        stream.wait_idle()
        gc.collect()
        end_rss = rss_mib()
        trimmed_rss = trimmed_rss_mib()
        steady_stats = dataclasses.asdict(node.stats)
        first = latency_window(stream, warmup_s, warmup_s + window_s)
        last = latency_window(stream, duration_s - window_s, duration_s)
        fault_records = []
        if faults:
            for name in STREAM_FAULTS:
                fault_records.append(run_fault(name, stream, logger))
                print(f'fault {name}: {fault_records[-1]["outcome"]}', file=sys.stderr, flush=True)
            fault_records.append(checkpoint_fault(context, sweeps, rate_hz))
        report = {
            'mode': 'real time',
            'registrar': (
                'CentroidRegistrar (stand-in)'
                if registrar == 'centroid'
                else "the node's default Registrar (packaged weights, default parameters)"
            ),
            'cpu_capability': torch.backends.cpu.get_cpu_capability(),
            'torch_threads': torch.get_num_threads(),
            'load_average_at_end': os.getloadavg(),
            'duration_s': duration_s,
            'rate_hz': rate_hz,
            'warmup_s': warmup_s,
            'window_s': window_s,
            'sweeps': {
                'simulated': num_sweeps,
                'points_mean': float(np.mean([len(s) for s in sweeps])),
            },
            'steady': {
                'published': steady_published,
                'received': steady_stats['received'],
                'processed': steady_stats['processed'],
                'dropped_keep_newest': steady_stats['dropped'],
                'lost_before_the_callback': steady_published - steady_stats['received'],
                'refused': steady_stats['rejected'],
                'malformed': steady_stats['malformed'],
                'invalid': steady_stats['invalid'],
                'predicted': steady_stats['predicted'],
                'resets': steady_stats['resets'],
                'processed_hz': steady_stats['processed'] / duration_s,
            },
            'rss_mib': {
                'after_warmup': start_rss,
                'end': end_rss,
                'growth': end_rss - start_rss,
                'max_during_run': max(r for _, r, _ in rss),
                'end_after_malloc_trim': trimmed_rss,
            },
            'rss_trace_mib_load': rss,
            'latency_per_minute': [
                {'minute': m, **latency_window(stream, 60.0 * m, 60.0 * (m + 1))}
                for m in range(int(duration_s // 60))
            ],
            'latency': {
                'first_window': first,
                'last_window': last,
                'p95_ratio_last_first': last.get('p95_ms', float('nan'))
                / first.get('p95_ms', float('nan')),
            },
            'errors_logged': logger.counts.get('error', 0),
            'warnings_logged': logger.counts.get('warning', 0) + logger.counts.get('warn', 0),
            'exceptions': exceptions,
            'faults': fault_records,
        }
    finally:
        executor.shutdown()
        thread.join(timeout=5.0)
        probe.destroy_node()
        node.destroy_node()
        rclpy.shutdown(context=context)
    report['summary'] = {
        'rss_growth_mib': report['rss_mib']['growth'],
        'p95_ms_first_last': [first.get('p95_ms'), last.get('p95_ms')],
        'p95_ratio_last_first': report['latency']['p95_ratio_last_first'],
        'published_received_processed_dropped': [
            report['steady'][k]
            for k in ('published', 'received', 'processed', 'dropped_keep_newest')
        ],
        'exceptions': len(exceptions),
        'errors_logged': report['errors_logged'],
        'faults': {
            f['fault']: {
                'registered_again': f.get('registered_again'),
                'diagnostics': (f.get('diagnostics') or f.get('diagnostics_at_start') or {}).get(
                    'level'
                ),
            }
            for f in report['faults']
        },
    }
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=10_000, help='frames to process')
    parser.add_argument('--points', type=int, default=2000, help='points per frame')
    parser.add_argument(
        '--malformed-every',
        type=int,
        default=100,
        help='every N-th message is malformed (0: never)',
    )
    parser.add_argument(
        '--warmup',
        type=int,
        default=500,
        help='frames before the memory baseline and the first window',
    )
    parser.add_argument(
        '--trace-python',
        action='store_true',
        help='measure the Python heap growth with tracemalloc (slower)',
    )
    parser.add_argument('--output', type=Path, help='write the figures as JSON')
    parser.add_argument(
        '--duration-min',
        type=float,
        help='real-time mode: publish sweeps at --rate-hz for this long (min), then the faults',
    )
    parser.add_argument('--rate-hz', type=float, default=10.0, help='real-time mode: rate')
    parser.add_argument(
        '--registrar',
        choices=('network', 'centroid'),
        default=None,
        help="real-time mode: the node's own Registrar (packaged weights; default) or the "
        'stand-in',
    )
    parser.add_argument('--warmup-min', type=float, default=2.0, help='real-time mode')
    parser.add_argument(
        '--window-min', type=float, default=5.0, help='real-time mode: latency windows (min)'
    )
    parser.add_argument('--sweeps', type=int, default=60, help='real-time mode: sweeps simulated')
    parser.add_argument('--no-faults', action='store_true', help='real-time mode: skip faults')
    args = parser.parse_args(argv)
    if args.duration_min is not None:
        report = realtime_soak(
            args.registrar or 'network',
            args.duration_min,
            args.rate_hz,
            args.warmup_min,
            args.window_min,
            args.sweeps,
            faults=not args.no_faults,
        )
        if args.output is not None:
            args.output.parent.mkdir(parents=True, exist_ok=True)
            args.output.write_text(json.dumps(report, indent=2) + '\n', encoding='utf-8')
        print(json.dumps(report['summary'], indent=2))
        return 0
    report = soak(args.frames, args.points, args.malformed_every, args.warmup, args.trace_python)
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(report, indent=2) + '\n', encoding='utf-8')
    memory, latency = report['rss_mib'], report['latency']
    print(
        f'{report["frames"]} frames of {report["points_per_frame"]} points in '
        f'{report["wall_s"]:.1f} s; statuses {report["statuses"]}'
    )
    print(
        f'RSS {memory["after_warmup"]:.1f} MiB after {report["warmup_frames"]} frames -> '
        f'{memory["end"]:.1f} MiB at the end (growth {memory["growth"]:+.2f} MiB, '
        f'max {memory["max_during_run"]:.1f} MiB); Python objects '
        f'{report["python_objects"]["after_warmup"]} -> {report["python_objects"]["end"]}'
    )
    if memory['end_after_malloc_trim'] is not None:
        print(f'RSS after malloc_trim: {memory["end_after_malloc_trim"]:.1f} MiB')
    if memory['python_heap_growth'] is not None:
        print(f'Python heap growth (tracemalloc): {memory["python_heap_growth"]:.3f} MiB')
    print(
        f'latency first {WINDOW}: median {latency["first_window"]["median_ms"]:.3f} ms, '
        f'p95 {latency["first_window"]["p95_ms"]:.3f} ms; last {WINDOW}: median '
        f'{latency["last_window"]["median_ms"]:.3f} ms, p95 '
        f'{latency["last_window"]["p95_ms"]:.3f} ms; ratio '
        f'{latency["median_ratio_last_first"]:.3f}; slope '
        f'{latency["slope_ms_per_1000_frames"]:+.4f} ms / 1000 frames'
    )
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
