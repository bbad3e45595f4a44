"""Callback latency and live behaviour of ``register_node``.

Figures for the node built in-process with its default registrar (the
packaged checkpoint, or ``--checkpoint``) and the default parameters:

* callback latency of 30k- and 120k-point frames: ``process_cloud`` called synchronously on
  ``--frames`` frames of each size; median and p95 of its wall time, and the medians of its
  stages (the registrar's ``prepare`` of the current frame, split into clean / voxel / normals /
  sample, the network, the ICP refinement, and the rest: message conversion, overlap cloud,
  publishing);
* a live run per size: a publisher node publishing ``sensor_msgs/PointCloud2`` on ``points`` at
  ``--rate-hz`` for ``--duration`` seconds, the node in threaded mode (newest frame wins), and a
  probe node on ``/register_node/odometry`` measuring the input-to-output delay (receive time
  minus the input ``header.stamp``, both the system clock); frames published, received,
  processed, dropped (the node's ``stats``), and the delay's median, p95 and maximum. Invalid
  registrations publish no odometry, so the delay covers the frames that published one.

Frames: the street scenario of :mod:`ropnet_ros.scenes` swept by a spinning LiDAR (32 beams for
sizes below 60k points, else 64; azimuths chosen from a probe scan so that a frame holds at
least the size), each frame then cut to exactly the size by a random subset in scan order.
The sensor drives at 3 m/s, 0.3 m between frames at 10 Hz. The live publisher cycles through
the same frames forwards and backwards (the motion stays continuous) with the current time as
stamp. Everything runs on a private ROS context and domain. Without a trained checkpoint the
network has random weights: its speed is real, the registration outcome (invalid frames) is not.

    python benchmarks/bench_node.py [--checkpoint PATH] [--sizes 30000,120000] [--frames 30] \\
        [--duration 60] [--rate-hz 10] [--json OUT]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
import torch
from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry
from node_frames import cloud_message, ping_pong, street_frames
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2

from ropnet_core.errors import InputError, RopnetError
from ropnet_ros.messages import ns_to_stamp_parts, stamp_to_ns
from ropnet_ros.register_node import RegisterNode
from ropnet_ros.simulate import START_STAMP_NS

DRAIN_TIMEOUT_S = 30.0
"""Longest wait, after the publisher stops, for the node to finish its last frame."""
DISCOVERY_TIMEOUT_S = 10.0


# ---------------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------------


def summary(values: Sequence[float]) -> dict[str, float | int | None]:
    """``count``, ``median``, ``p95``, ``mean``, ``max`` of ``values`` (None when empty)."""
    if not len(values):
        return {'count': 0, 'median': None, 'p95': None, 'mean': None, 'max': None}
    array = np.asarray(values, dtype=np.float64)
    return {
        'count': len(array),
        'median': float(np.median(array)),
        'p95': float(np.percentile(array, 95)),
        'mean': float(array.mean()),
        'max': float(array.max()),
    }


def ms(value: float | None) -> str:
    """Seconds as milliseconds for the tables; '-' for None."""
    return '-' if value is None else f'{1e3 * value:.1f}'


# ---------------------------------------------------------------------------------------------
# The node
# ---------------------------------------------------------------------------------------------


def make_node(context: Context, checkpoint: str, threaded: bool) -> RegisterNode:
    """``register_node`` with its default registrar; ``checkpoint`` '' is the packaged one.

    Raises:
        RopnetError: the checkpoint cannot be loaded (``CheckpointError``).
    """
    overrides = [Parameter('checkpoint', Parameter.Type.STRING, checkpoint)]
    return RegisterNode(threaded=threaded, context=context, parameter_overrides=overrides)


class StageTimer:
    """Stands between the node's tracker and its registrar and times their two calls.

    The node's own registrar does the work; this only records, per call, the wall time of
    ``prepare`` (with the cloud's own stage timings) and of ``register``.

    Args:
        registrar: the node's registrar.
    """

    def __init__(self, registrar: Any) -> None:
        self.registrar = registrar
        self.prepare_s: list[float] = []
        self.prepare_stages_s: list[dict[str, float]] = []
        self.register_s: list[float] = []

    def prepare(self, cloud: np.ndarray) -> Any:
        """The registrar's ``prepare``, timed."""
        start = time.perf_counter()
        prepared = self.registrar.prepare(cloud)
        self.prepare_s.append(time.perf_counter() - start)
        self.prepare_stages_s.append(dict(getattr(prepared, 'timings_s', {})))
        return prepared

    def register(self, source: Any, target: Any) -> Any:
        """The registrar's ``register``, timed."""
        start = time.perf_counter()
        registration = self.registrar.register(source, target)
        self.register_s.append(time.perf_counter() - start)
        return registration


def timed_record(
    node: RegisterNode, timer: StageTimer, msg: PointCloud2, num_points: int
) -> dict[str, Any]:
    """One synchronous ``process_cloud`` call: its wall time, status, the stages the registrar
    ran for it (seconds) and the registration's fitness and validity."""
    prepare_calls, register_calls = len(timer.prepare_s), len(timer.register_s)
    start = time.perf_counter()
    result = node.process_cloud(msg)
    callback_s = time.perf_counter() - start
    record: dict[str, Any] = {
        'points': num_points,
        'callback_s': callback_s,
        'status': 'refused' if result is None else result.status.value,
    }
    if len(timer.prepare_s) > prepare_calls:
        record['prepare_s'] = timer.prepare_s[-1]
        record['prepare_stages_s'] = timer.prepare_stages_s[-1]
    if len(timer.register_s) > register_calls:
        record['register_s'] = timer.register_s[-1]
    if result is not None and result.registration is not None:
        registration = result.registration
        record['network_s'] = float(registration.timings_s.get('network', math.nan))
        record['refine_s'] = float(registration.timings_s.get('refine', math.nan))
        record['fitness'] = float(registration.fitness)
        record['valid'] = bool(registration.valid)
    if 'prepare_s' in record and 'register_s' in record:
        record['other_s'] = callback_s - record['prepare_s'] - record['register_s']
    return record


def latency_summary(records: list[dict[str, Any]], stats: dict[str, Any]) -> dict[str, Any]:
    """The summaries of the per-frame records (the first, the reference, is left out of the
    latency figures) and the records themselves."""
    timed = [r for r in records[1:] if 'register_s' in r]
    stages: dict[str, Any] = {
        name: summary([r[name] for r in timed if name in r])
        for name in ('prepare_s', 'network_s', 'refine_s', 'register_s', 'other_s')
    }
    for stage in ('clean', 'voxel', 'normals', 'sample'):
        stages[f'prepare_{stage}_s'] = summary(
            [r['prepare_stages_s'][stage] for r in timed if stage in r.get('prepare_stages_s', {})]
        )
    statuses: dict[str, int] = {}
    for record in records[1:]:
        statuses[record['status']] = statuses.get(record['status'], 0) + 1
    return {
        'frames_timed': len(records) - 1,
        'points': summary([r['points'] for r in records]),
        'callback_s': summary([r['callback_s'] for r in records[1:]]),
        'first_frame_callback_s': records[0]['callback_s'],
        'stages_s': stages,
        'statuses': statuses,
        'fitness': summary([r['fitness'] for r in timed if 'fitness' in r]),
        'node_stats': stats,
        'frames': records,
    }


def measure_latency(
    context: Context, checkpoint: str, frames: list[np.ndarray], rate_hz: float
) -> dict[str, Any]:
    """Synchronous ``process_cloud`` on ``frames``; the first only becomes the reference.

    Args:
        context: initialised ROS context.
        checkpoint: node parameter ``checkpoint``.
        frames: (N, 3) clouds in time order; ``len(frames) - 1`` are registered and timed.
        rate_hz: stamp spacing (Hz).

    Returns:
        Per-frame records and their summaries (seconds).
    """
    node = make_node(context, checkpoint, threaded=False)
    try:
        timer = StageTimer(node.tracker.registrar)
        node.tracker.registrar = timer
        records = []
        for index, points in enumerate(frames):
            msg = cloud_message(points, START_STAMP_NS + round(index * 1e9 / rate_hz))
            records.append(timed_record(node, timer, msg, len(points)))
        stats = dataclasses.asdict(node.stats)
    finally:
        node.destroy_node()
    return latency_summary(records, stats)


class LiveRun:
    """A publisher of PointCloud2 frames, the threaded node and an odometry probe.

    Args:
        context: initialised ROS context.
        node: ``register_node`` in threaded mode.
        messages: the frames to publish, cycled in :func:`ping_pong` order.
        rate_hz: publishing rate (Hz).
    """

    def __init__(
        self, context: Context, node: RegisterNode, messages: list[PointCloud2], rate_hz: float
    ) -> None:
        self.node = node
        self.messages = messages
        self.order = ping_pong(len(messages))
        self.lock = threading.Lock()
        self.published_ns: list[int] = []
        self.published_set: set[int] = set()
        self.delays_s: list[float] = []
        self.unknown_outputs = 0
        self.publishing = False
        self.source = Node('bench_points_publisher', context=context)
        self.publisher = self.source.create_publisher(
            PointCloud2, node.subscription.topic_name, qos_profile_sensor_data
        )
        self.probe = Node('bench_odometry_probe', context=context)
        self.probe.create_subscription(
            Odometry, node.odometry_pub.topic_name, self._on_odometry, 10
        )
        self.timer = self.source.create_timer(1.0 / rate_hz, self._publish)
        self.executor = MultiThreadedExecutor(num_threads=3, context=context)
        for member in (node, self.source, self.probe):
            self.executor.add_node(member)
        self.spinner = threading.Thread(
            target=self.executor.spin, name='bench_executor', daemon=True
        )

    def _publish(self) -> None:
        if not self.publishing:
            return
        with self.lock:
            count = len(self.published_ns)
        msg = self.messages[self.order[count % len(self.order)]]
        now_ns = time.time_ns()
        sec, nanosec = ns_to_stamp_parts(now_ns)
        msg.header.stamp = Time(sec=sec, nanosec=nanosec)
        with self.lock:
            self.published_ns.append(now_ns)
            self.published_set.add(now_ns)
        self.publisher.publish(msg)

    def _on_odometry(self, msg: Odometry) -> None:
        received_ns = time.time_ns()
        stamp_ns = stamp_to_ns(msg.header.stamp)
        with self.lock:
            if stamp_ns in self.published_set:
                self.delays_s.append((received_ns - stamp_ns) * 1e-9)
            else:
                self.unknown_outputs += 1

    def _wait(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    def run(self, duration_s: float) -> dict[str, Any]:
        """Publish for ``duration_s``, let the node finish, and return the figures."""
        self.spinner.start()
        try:
            connected = self._wait(
                lambda: (
                    self.publisher.get_subscription_count() > 0
                    and self.node.odometry_pub.get_subscription_count() > 0
                ),
                DISCOVERY_TIMEOUT_S,
            )
            if not connected:
                raise InputError(
                    'the publisher, node and probe did not discover each other '
                    f'within {DISCOVERY_TIMEOUT_S} s'
                )
            start = time.monotonic()
            self.publishing = True
            time.sleep(duration_s)
            self.publishing = False
            publish_s = time.monotonic() - start
            stats = self.node.stats

            def drained() -> bool:
                handled = stats.processed + stats.dropped + stats.malformed + stats.rejected
                return handled >= stats.received

            drained_in_time = self._wait(drained, DRAIN_TIMEOUT_S)
            time.sleep(0.5)  # the last odometry message on its way to the probe
        finally:
            self.executor.shutdown(timeout_sec=5.0)
            self.spinner.join(timeout=5.0)
        with self.lock:
            stamps = np.asarray(self.published_ns, dtype=np.int64)
            delays = list(self.delays_s)
        node_stats = dataclasses.asdict(self.node.stats)
        intervals_s = np.diff(stamps) * 1e-9
        return {
            'duration_s': publish_s,
            'published': len(stamps),
            'publish_rate_hz': (len(stamps) - 1) / ((stamps[-1] - stamps[0]) * 1e-9)
            if len(stamps) > 1
            else None,
            'largest_publish_gap_s': float(intervals_s.max()) if len(intervals_s) else None,
            'received': node_stats['received'],
            'lost_in_transport': len(stamps) - node_stats['received'],
            'processed': node_stats['processed'],
            'dropped': node_stats['dropped'],
            'invalid': node_stats['invalid'],
            'rejected': node_stats['rejected'],
            'odometry_received': len(delays),
            'unknown_outputs': self.unknown_outputs,
            'drained': drained_in_time,
            'delay_s': summary(delays),
            'node_stats': node_stats,
        }

    def close(self) -> None:
        """Destroy the helper nodes and the node."""
        self.source.destroy_node()
        self.probe.destroy_node()
        self.node.destroy_node()


def measure_live(
    context: Context, checkpoint: str, frames: list[np.ndarray], duration_s: float, rate_hz: float
) -> dict[str, Any]:
    """One live run (see :class:`LiveRun`) with the node in threaded mode."""
    messages = [cloud_message(points, START_STAMP_NS) for points in frames]
    node = make_node(context, checkpoint, threaded=True)
    live = LiveRun(context, node, messages, rate_hz)
    try:
        return live.run(duration_s)
    finally:
        live.close()


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------


def print_latency(results: dict[int, dict[str, Any]]) -> None:
    """The latency table (ms)."""
    print('callback latency, process_cloud synchronously (ms; stages are medians):')
    header = (
        f'{"points":>8} {"frames":>6} {"median":>8} {"p95":>8} {"max":>8} | '
        f'{"prepare":>8} {"clean":>6} {"voxel":>6} {"normals":>7} {"sample":>6} '
        f'{"network":>8} {"refine":>7} {"other":>6} | statuses'
    )
    print(header)
    for size, result in results.items():
        callback, stages = result['callback_s'], result['stages_s']
        statuses = ', '.join(f'{k} {v}' for k, v in sorted(result['statuses'].items()))
        print(
            f'{size:>8} {result["frames_timed"]:>6} {ms(callback["median"]):>8} '
            f'{ms(callback["p95"]):>8} {ms(callback["max"]):>8} | '
            f'{ms(stages["prepare_s"]["median"]):>8} '
            f'{ms(stages["prepare_clean_s"]["median"]):>6} '
            f'{ms(stages["prepare_voxel_s"]["median"]):>6} '
            f'{ms(stages["prepare_normals_s"]["median"]):>7} '
            f'{ms(stages["prepare_sample_s"]["median"]):>6} '
            f'{ms(stages["network_s"]["median"]):>8} {ms(stages["refine_s"]["median"]):>7} '
            f'{ms(stages["other_s"]["median"]):>6} | {statuses}'
        )


def print_live(results: dict[int, dict[str, Any]], rate_hz: float) -> None:
    """The live-run table."""
    print(
        f'live run, publisher at {rate_hz:g} Hz, threaded node (delay: odometry receive time '
        '- input stamp, ms):'
    )
    print(
        f'{"points":>8} {"secs":>5} {"rate":>5} {"pub":>5} {"recv":>5} {"proc":>5} '
        f'{"drop":>5} {"inval":>5} {"odom":>5} {"median":>8} {"p95":>8} {"max":>8}'
    )
    for size, r in results.items():
        delay = r['delay_s']
        rate = '-' if r['publish_rate_hz'] is None else f'{r["publish_rate_hz"]:.1f}'
        print(
            f'{size:>8} {r["duration_s"]:>5.0f} {rate:>5} {r["published"]:>5} '
            f'{r["received"]:>5} {r["processed"]:>5} {r["dropped"]:>5} {r["invalid"]:>5} '
            f'{r["odometry_received"]:>5} {ms(delay["median"]):>8} {ms(delay["p95"]):>8} '
            f'{ms(delay["max"]):>8}'
        )


def parse_sizes(text: str) -> list[int]:
    """'30000,120000' -> [30000, 120000]."""
    try:
        sizes = [int(part) for part in text.split(',') if part.strip()]
    except ValueError as err:
        raise InputError(f'--sizes must be integers separated by commas, got {text!r}') from err
    if not sizes or min(sizes) < 100:
        raise InputError(f'--sizes needs sizes of at least 100 points, got {text!r}')
    return sizes


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        '--checkpoint',
        default='',
        help='checkpoint (node parameter checkpoint; default: the packaged one)',
    )
    parser.add_argument('--sizes', default='30000,120000', help='points per frame, comma list')
    parser.add_argument(
        '--frames',
        type=int,
        default=30,
        help='timed frames per size (one more is simulated as the reference)',
    )
    parser.add_argument(
        '--duration', type=float, default=60.0, help='live run per size (s); 0 skips it'
    )
    parser.add_argument('--rate-hz', type=float, default=10.0, help='frame rate (Hz)')
    parser.add_argument('--seed', type=int, default=0, help='street layout and noise seed')
    parser.add_argument('--threads', type=int, default=0, help='torch threads (0: default)')
    parser.add_argument(
        '--domain-id',
        type=int,
        default=200 + os.getpid() % 30,
        help='ROS domain of the private context',
    )
    parser.add_argument('--json', type=Path, help='write the figures to this JSON file')
    return parser


def new_report(args: argparse.Namespace, sizes: list[int]) -> dict[str, Any]:
    """The report's settings and machine, its measurements still empty."""
    return {
        'checkpoint': args.checkpoint or 'packaged default',
        'sizes': sizes,
        'frames': args.frames,
        'duration_s': args.duration,
        'rate_hz': args.rate_hz,
        'seed': args.seed,
        'torch_threads': torch.get_num_threads(),
        'cpus': os.cpu_count(),
        'load_average_start': os.getloadavg()[0],
        'platform': platform.platform(),
        'parameters': 'defaults but checkpoint',
        'latency': {},
        'live': {},
    }


def measure_size(args: argparse.Namespace, context: Context, size: int, report: dict) -> None:
    """Simulate the frames of one size, then its latency and (``--duration``) live figures
    into ``report``."""
    start = time.perf_counter()
    frames = street_frames(size, args.frames + 1, args.rate_hz, args.seed)
    print(
        f'{size} points: {len(frames)} street frames simulated in '
        f'{time.perf_counter() - start:.1f} s',
        flush=True,
    )
    report['latency'][size] = measure_latency(context, args.checkpoint, frames, args.rate_hz)
    if args.duration > 0:
        report['live'][size] = measure_live(
            context, args.checkpoint, frames, args.duration, args.rate_hz
        )


def print_and_write(report: dict[str, Any], args: argparse.Namespace) -> None:
    """The tables, and the report as JSON with ``--json``."""
    print_latency(report['latency'])
    if report['live']:
        print_live(report['live'], args.rate_hz)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + '\n', encoding='utf-8')
        print(f'figures written to {args.json}')


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns 0, or 1 on an error (e.g. no checkpoint)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        sizes = parse_sizes(args.sizes)
        if args.frames < 1 or args.rate_hz <= 0 or args.duration < 0:
            raise InputError('--frames must be >= 1, --rate-hz > 0 and --duration >= 0')
    except InputError as err:
        parser.error(str(err))
    if args.threads:
        torch.set_num_threads(args.threads)
    report = new_report(args, sizes)
    print(
        f'register_node benchmark: checkpoint {report["checkpoint"]}, default parameters, '
        f'torch threads {report["torch_threads"]}, load average '
        f'{report["load_average_start"]:.1f} on {report["cpus"]} CPUs'
    )
    context = Context()
    rclpy.init(context=context, domain_id=args.domain_id)
    try:
        for size in sizes:
            measure_size(args, context, size, report)
    except RopnetError as err:
        print(f'bench_node: error: {err}', file=sys.stderr)
        return 1
    finally:
        rclpy.try_shutdown(context=context)
    report['load_average_end'] = os.getloadavg()[0]
    print_and_write(report, args)
    return 0


if __name__ == '__main__':
    sys.exit(main())
