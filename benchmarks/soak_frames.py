"""The frame-count soak of ``register_node``: a cheap stand-in registrar, synthetic frames and
malformed messages through the node's callback, memory and latency measured over the run.

Used by ``soak.py`` (its default mode); the real-time mode reuses the stand-in registrar and
the memory probes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import resource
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


@dataclass
class FrameRun:
    """What one pass of the frame-count soak measured."""

    latencies_s: np.ndarray
    """(frames,) callback wall time of each frame (s)."""
    statuses: dict[str, int]
    rss_trace: list[tuple[int, float]]
    """(frame index, RSS in MiB) every 250 frames and at the last one."""
    start_rss: float
    start_objects: float
    end_rss: float
    end_objects: float
    python_heap_growth: float | None
    trimmed_rss: float | None


def process_frames(
    node: RegisterNode,
    points: np.ndarray,
    rng: np.random.Generator,
    frames: int,
    malformed_every: int,
    warmup: int,
    trace_python: bool,
) -> FrameRun:
    """Feed ``frames`` messages to the node's callback, diagnostics every 10 frames, and
    measure memory after the warm-up and at the end."""
    # Preallocated: a growing list of floats would itself add 32 bytes per frame to the RSS.
    latencies = np.empty(frames)
    statuses: dict[str, int] = {}
    rss: list[tuple[int, float]] = []
    start_rss = start_objects = 0.0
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
    return FrameRun(
        latencies_s=latencies,
        statuses=statuses,
        rss_trace=rss,
        start_rss=start_rss,
        start_objects=start_objects,
        end_rss=end_rss,
        end_objects=end_objects,
        python_heap_growth=python_heap_growth,
        trimmed_rss=trimmed_rss_mib(),
    )


def frame_report(
    run: FrameRun,
    node: RegisterNode,
    num_points: int,
    malformed_every: int,
    warmup: int,
    wall_s: float,
) -> dict[str, Any]:
    """The figures of a frame-count soak (see ``soak.py``'s docstring)."""
    frames = len(run.latencies_s)
    latency_ms = run.latencies_s * 1e3
    first = window_stats(latency_ms[warmup : warmup + WINDOW])
    last = window_stats(latency_ms[-WINDOW:])
    slope = np.polyfit(np.arange(frames - warmup), latency_ms[warmup:], 1)[0]
    return {
        'frames': frames,
        'points_per_frame': num_points,
        'warmup_frames': warmup,
        'malformed_every': malformed_every,
        'statuses': run.statuses,
        'registrar': 'CentroidRegistrar (centroid difference, k-d tree fitness)',
        'wall_s': wall_s,
        'rss_mib': {
            'after_warmup': run.start_rss,
            'end': run.end_rss,
            'growth': run.end_rss - run.start_rss,
            'max_during_run': max(r for _, r in run.rss_trace),
            'end_after_malloc_trim': run.trimmed_rss,
            'python_heap_growth': run.python_heap_growth,
            'peak_maxrss': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        },
        'rss_trace_mib': run.rss_trace,
        'python_objects': {'after_warmup': run.start_objects, 'end': run.end_objects},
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


def soak(
    frames: int, num_points: int, malformed_every: int, warmup: int, trace_python: bool = False
) -> dict[str, Any]:
    """Run the soak; returns the figures (see ``soak.py``'s docstring).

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
    start = time.perf_counter()
    try:
        run = process_frames(node, points, rng, frames, malformed_every, warmup, trace_python)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    wall_s = time.perf_counter() - start
    return frame_report(run, node, num_points, malformed_every, warmup, wall_s)
