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
import json
from pathlib import Path
from typing import Any

from soak_frames import WINDOW, soak
from soak_realtime import realtime_soak


def build_parser() -> argparse.ArgumentParser:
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
    return parser


def write_report(report: dict[str, Any], output: Path | None) -> None:
    """The whole report as JSON at ``output`` (nothing without one)."""
    if output is not None:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(report, indent=2) + '\n', encoding='utf-8')


def print_frame_report(report: dict[str, Any]) -> None:
    """The frame-count soak's figures, a few lines."""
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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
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
        write_report(report, args.output)
        print(json.dumps(report['summary'], indent=2))
        return 0
    report = soak(args.frames, args.points, args.malformed_every, args.warmup, args.trace_python)
    write_report(report, args.output)
    print_frame_report(report)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
