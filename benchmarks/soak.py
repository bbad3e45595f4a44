"""Soak test of ``register_node``'s callback: memory stays bounded and latency does not drift.

Runs ``--frames`` (default 10,000) sensor frames of a moving scene through
:meth:`ropnet_ros.register_node.RegisterNode.process_cloud` (in-process, ``threaded=False``, on
a private rclpy context; every output is really published), with a malformed message every
``--malformed-every`` frames and ``/diagnostics`` every 10 frames, as a node would see them.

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
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import gc
import json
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
    args = parser.parse_args(argv)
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
