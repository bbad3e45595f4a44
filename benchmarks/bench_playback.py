"""Real-time playback of the simulated rolling-shutter street through ``register_node``.

The sweeps of ``ropnet-simulate --scene street --rolling-shutter`` (the same scenario, seed and
stamps; x, y, z float32 and ``t`` uint32, ns after the stamp) are published at ``--rate-hz`` on
the node's ``points`` topic (``qos_profile_sensor_data``, as LiDAR drivers publish), on the
schedule of a sensor: sweep *i* at ``start + i / rate``, each stamped with its simulated stamp.
The node runs as on a robot: ``threaded=True`` (its subscription fills a keep-newest slot that
its worker thread empties), parameters from ``--params-file`` files in order (by default
``config/register_node.yaml`` then ``config/lidar.yaml``, as the launch file's ``preset:=lidar``
sets them), the packaged weights. A sweep that arrives while an older one still waits in the
slot replaces it: the node counts it as dropped.

Reported: sweeps published, received, processed, dropped (the node's counters) and which ones
were not processed, split by what the worker was busy with when they were published (a sweep
the network registered, or one the map did); each processed sweep's ``process_cloud`` time
(median, p95, max; the sweeps the network registered listed apart), the delay from publishing
to the odometry's arrival at a probe, and the ATE of the published odometry against the
simulated poses at the stamps (SE(3)-aligned).

    OMP_WAIT_POLICY=PASSIVE python benchmarks/bench_playback.py [--frames 200] [--rate-hz 10] \\
        [--speed 3] [--params-file config/register_node.yaml --params-file config/lidar.yaml] \\
        [--threads 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
import torch
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from ropnet_ros.messages import stamp_to_ns
from ropnet_ros.pointcloud2 import to_ros_msg
from ropnet_ros.register_node import RegisterNode
from ropnet_ros.scenes import make_scenario
from ropnet_ros.simulate import SimulatedFrame, simulate_frames
from ropnet_ros.trajectory import Trajectory, absolute_trajectory_error, associate

REPO = Path(__file__).resolve().parent.parent
DEFAULT_PARAMS = (REPO / 'config' / 'register_node.yaml', REPO / 'config' / 'lidar.yaml')
FRAME_ID = 'sensor'
DISCOVERY_TIMEOUT_S = 10.0
DRAIN_TIMEOUT_S = 60.0


def street_sweeps(count: int, rate_hz: float, speed_m_s: float, seed: int) -> list[Any]:
    """The rolling-shutter street as ``ropnet-simulate`` makes it (``SimulatedFrame`` list)."""
    scenario = make_scenario(
        'street',
        seed,
        duration_s=(count - 1) / rate_hz,
        rolling_shutter=True,
        speed_m_s=speed_m_s,
    )
    return list(simulate_frames(scenario, count, rate_hz, seed))


def sweep_message(frame: SimulatedFrame) -> PointCloud2:
    """The sweep as a driver publishes it: x, y, z float32 and ``t`` uint32 (ns after the
    stamp), stamped with the sweep's stamp."""
    cloud = np.zeros(len(frame.points), dtype=[('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('t', 'u4')])
    cloud['x'], cloud['y'], cloud['z'] = np.asarray(frame.points, dtype=np.float32).T
    cloud['t'] = np.rint(np.asarray(frame.times_s) * 1e9).astype(np.uint32)
    header = Header(frame_id=FRAME_ID)
    header.stamp.sec, header.stamp.nanosec = divmod(int(frame.stamp_ns), 10**9)
    return to_ros_msg(cloud, header, PointCloud2, PointField)


def summary_ms(seconds: Sequence[float]) -> dict[str, float | int | None]:
    """Count, median, p95 and max of ``seconds``, in ms."""
    if not seconds:
        return {'count': 0, 'median': None, 'p95': None, 'max': None}
    ms = 1e3 * np.asarray(seconds)
    return {
        'count': len(ms),
        'median': float(np.median(ms)),
        'p95': float(np.percentile(ms, 95)),
        'max': float(ms.max()),
    }


def frames_behind_network(
    not_processed: list[int],
    published_at: dict[int, float],
    windows: dict[int, tuple[float, float]],
    network: list[int],
) -> list[int]:
    """The sweeps never processed that were published while the worker processed a sweep the
    network registered (``windows``: each processed sweep's start and end, monotonic s)."""

    def busy_with(index: int) -> int | None:
        """The sweep the worker was processing when sweep ``index`` was published."""
        when = published_at.get(index, float('nan'))
        return next((i for i, (a, b) in windows.items() if a <= when <= b), None)

    return [i for i in not_processed if busy_with(i) in network]


class Playback:
    """The node, a publisher of the sweeps and an odometry probe on one private context.

    Args:
        context: initialised ROS context.
        node: ``register_node`` in threaded mode.
        frames: the sweeps, in time order.
        rate_hz: publishing rate (Hz).
    """

    def __init__(
        self, context: Context, node: RegisterNode, frames: list[Any], rate_hz: float
    ) -> None:
        self.node, self.frames, self.period_s = node, frames, 1.0 / rate_hz
        self.messages = [sweep_message(frame) for frame in frames]
        self.index_of = {int(frame.stamp_ns): frame.index for frame in frames}
        self.lock = threading.Lock()
        self.published_at: dict[int, float] = {}
        self.delay_s: dict[int, float] = {}
        self.poses: dict[int, np.ndarray] = {}
        self.process_s: dict[int, float] = {}
        self.process_window: dict[int, tuple[float, float]] = {}
        self.network_frames: set[int] = set()
        self._wrap_process_cloud()
        self.probe = Node('playback_probe', context=context)
        self.publisher = self.probe.create_publisher(
            PointCloud2, node.subscription.topic_name, qos_profile_sensor_data
        )
        self.probe.create_subscription(
            Odometry, node.odometry_pub.topic_name, self._on_odometry, 50
        )
        self.executor = MultiThreadedExecutor(num_threads=2, context=context)
        for member in (node, self.probe):
            self.executor.add_node(member)
        self.spinner = threading.Thread(target=self.executor.spin, daemon=True)

    def _wrap_process_cloud(self) -> None:
        """Time the worker's ``process_cloud`` calls and note those the network registered."""
        process_cloud, tracker = self.node.process_cloud, self.node.tracker

        def timed(msg: PointCloud2, *args: Any, **kwargs: Any) -> Any:
            index = self.index_of.get(stamp_to_ns(msg.header.stamp), -1)
            networks = tracker.num_frame_registrations
            start, began = time.perf_counter(), time.monotonic()
            try:
                return process_cloud(msg, *args, **kwargs)
            finally:
                with self.lock:
                    self.process_s[index] = time.perf_counter() - start
                    self.process_window[index] = (began, time.monotonic())
                    if tracker.num_frame_registrations > networks:
                        self.network_frames.add(index)

        self.node.process_cloud = timed  # type: ignore[method-assign]

    def _on_odometry(self, msg: Odometry) -> None:
        now = time.monotonic()
        index = self.index_of.get(stamp_to_ns(msg.header.stamp))
        if index is None:
            return
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        from scipy.spatial.transform import Rotation

        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        pose[:3, 3] = p.x, p.y, p.z
        with self.lock:
            self.poses[index] = pose
            if index in self.published_at:
                self.delay_s[index] = now - self.published_at[index]

    def _wait(self, predicate: Any, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    def run(self) -> dict[str, Any]:
        """Publish every sweep on schedule, wait for the node to finish, return the figures."""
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
                raise RuntimeError('the publisher, node and probe did not discover each other')
            load_start = os.getloadavg()
            start = time.monotonic()
            late_s = []
            for index, msg in enumerate(self.messages):
                due = start + index * self.period_s
                pause = due - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
                now = time.monotonic()
                late_s.append(now - due)
                with self.lock:
                    self.published_at[index] = now
                self.publisher.publish(msg)
            publish_s = time.monotonic() - start
            stats = self.node.stats

            def settled() -> bool:
                handled = stats.processed + stats.dropped + stats.malformed + stats.rejected
                return handled >= stats.received

            time.sleep(1.0)  # the last sweeps on their way to the node
            drained = self._wait(settled, DRAIN_TIMEOUT_S)
            time.sleep(0.5)  # the last odometry on its way to the probe
            load_end = os.getloadavg()
        finally:
            self.executor.shutdown(timeout_sec=5.0)
            self.spinner.join(timeout=5.0)
        return self._report(publish_s, late_s, drained, load_start, load_end)

    def _report(
        self,
        publish_s: float,
        late_s: list[float],
        drained: bool,
        load_start: tuple[float, ...],
        load_end: tuple[float, ...],
    ) -> dict[str, Any]:
        stats = self.node.stats
        with self.lock:
            processed = sorted(i for i in self.process_s if i >= 0)
            poses = dict(self.poses)
            network = sorted(self.network_frames)
            process_s = dict(self.process_s)
            delays = list(self.delay_s.values())
            windows = dict(self.process_window)
            published_at = dict(self.published_at)
        count = len(self.frames)
        not_processed = sorted(set(range(count)) - set(processed))
        behind_network = frames_behind_network(not_processed, published_at, windows, network)
        map_s = [process_s[i] for i in processed if i not in network and i != 0]
        report: dict[str, Any] = {
            'frames': count,
            'rate_hz': 1.0 / self.period_s,
            'published': count,
            'publish_s': publish_s,
            'publish_late_ms': summary_ms(late_s),
            'received': stats.received,
            'processed': stats.processed,
            'dropped': stats.dropped,
            'invalid': stats.invalid,
            'rejected': stats.rejected,
            'malformed': stats.malformed,
            'drained': drained,
            'not_processed_frames': not_processed,
            'not_processed_behind_network': len(behind_network),
            'not_processed_behind_map': len(not_processed) - len(behind_network),
            'network_frames': network,
            'process_ms': summary_ms([process_s[i] for i in processed if i != 0]),
            'process_map_ms': summary_ms(map_s),
            'process_network_ms': [1e3 * process_s[i] for i in network],
            'delay_ms': summary_ms(delays),
            'odometry_received': len(poses),
            'load_average_start': load_start,
            'load_average_end': load_end,
        }
        if len(poses) >= 3:
            report['ate_m'] = self._ate_m(poses)
        return report

    def _ate_m(self, poses: dict[int, np.ndarray]) -> float:
        """ATE RMSE (m) of the odometry received, by sweep index, against the true poses."""
        stamps = np.array([int(self.frames[i].stamp_ns) for i in sorted(poses)], dtype=np.int64)
        estimate = Trajectory(stamps, np.stack([poses[i] for i in sorted(poses)]))
        truth_stamps = np.array([int(f.stamp_ns) for f in self.frames], dtype=np.int64)
        truth = Trajectory(truth_stamps, np.stack([f.T_world_sensor for f in self.frames]))
        index_estimate, index_truth = associate(estimate, truth)
        ate = absolute_trajectory_error(estimate.subset(index_estimate), truth.subset(index_truth))
        return float(ate.stats.rmse)

    def close(self) -> None:
        """Destroy the probe and the node."""
        self.probe.destroy_node()
        self.node.destroy_node()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=200)
    parser.add_argument('--rate-hz', type=float, default=10.0)
    parser.add_argument('--speed', type=float, default=3.0, help='street speed (m/s)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument(
        '--params-file',
        action='append',
        type=Path,
        help='node parameter file, in order (repeatable; default: register_node.yaml, lidar.yaml)',
    )
    parser.add_argument('--threads', type=int, default=0, help='torch threads; 0: as is')
    parser.add_argument('--json', type=Path, help='write the report here')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns 0, or 1 when the node cannot be built."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.frames < 3 or not args.rate_hz > 0:
        parser.error('--frames must be >= 3 and --rate-hz > 0')
    if args.threads:
        torch.set_num_threads(args.threads)
    params = args.params_file or list(DEFAULT_PARAMS)
    frames = street_sweeps(args.frames, args.rate_hz, args.speed, args.seed)
    cli_args = ['--ros-args']
    for path in params:
        cli_args += ['--params-file', str(path)]
    context = Context()
    rclpy.init(context=context, domain_id=100 + os.getpid() % 50)
    try:
        node = RegisterNode(threaded=True, context=context, cli_args=cli_args)
        playback = Playback(context, node, frames, args.rate_hz)
        try:
            print(
                f'{len(frames)} sweeps, median {int(np.median([len(f.points) for f in frames]))} '
                f'points, {args.rate_hz:g} Hz; cpu {torch.backends.cpu.get_cpu_capability()}, '
                f'torch threads {torch.get_num_threads()}, OMP_WAIT_POLICY '
                f'{os.environ.get("OMP_WAIT_POLICY", "unset")}; '
                f'params {", ".join(str(p) for p in params)}; load {os.getloadavg()}',
                flush=True,
            )
            report = playback.run()
        finally:
            playback.close()
    finally:
        rclpy.shutdown(context=context)
    report.update(
        cpu_capability=torch.backends.cpu.get_cpu_capability(),
        torch_threads=torch.get_num_threads(),
        omp_wait_policy=os.environ.get('OMP_WAIT_POLICY', ''),
        params_files=[str(p) for p in params],
        map_backend=getattr(node.tracker.local_map, 'backend', ''),
    )
    print(json.dumps(report, indent=2))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + '\n', encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
