"""The real-time soak of ``register_node``: simulated sweeps published at a rate through the
node's subscription, keep-newest slot and worker thread; memory and latency over the run, then
the faults (``soak_faults.py``).

Used by ``soak.py --duration-min``.
"""

from __future__ import annotations

import dataclasses
import gc
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from rclpy.context import Context
from soak_faults import run_faults
from soak_frames import CentroidRegistrar, rss_mib, trimmed_rss_mib
from soak_stream import LogRecorder, Stream, latency_window, spin_in_thread, street_sweeps

from ropnet_ros.register_node import RegisterNode

RSS_PERIOD_S = 10.0
"""Seconds between RSS samples in real-time mode."""


@dataclass(frozen=True)
class RealtimeSettings:
    """What a real-time soak runs (times in seconds)."""

    registrar: str
    """``network`` (the node's own Registrar) or ``centroid`` (the stand-in)."""
    duration_s: float
    rate_hz: float
    warmup_s: float
    window_s: float
    num_sweeps: int


@dataclass
class SteadyRun:
    """What the steady phase (before the faults) measured."""

    published: int
    stats: dict[str, Any]
    """The node's ``stats`` at the end of the phase."""
    rss_trace: list[tuple[float, float, float]]
    """(seconds since the start, RSS in MiB, 1-minute load average) every ``RSS_PERIOD_S``."""
    start_rss: float
    end_rss: float
    trimmed_rss: float | None
    first: dict[str, float]
    last: dict[str, float]


def collect_thread_exceptions() -> list[str]:
    """The list that every uncaught exception of a thread is appended to from now on."""
    exceptions: list[str] = []
    threading.excepthook = lambda args: exceptions.append(
        f'{args.thread.name if args.thread else "?"}: {args.exc_type.__name__}: {args.exc_value}'
    )
    return exceptions


def publish_steadily(
    stream: Stream, duration_s: float, warmup_s: float
) -> tuple[list[tuple[float, float, float]], float]:
    """Publish good sweeps at the stream's rate for ``duration_s``; returns the RSS trace and
    the RSS once the warm-up is over (MiB)."""
    rss: list[tuple[float, float, float]] = []
    start_rss = float('nan')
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
    return rss, start_rss


def steady_run(stream: Stream, node: RegisterNode, settings: RealtimeSettings) -> SteadyRun:
    """The steady phase: sweeps at the rate, then the memory and the first and last latency
    windows once the node is idle."""
    duration_s, window_s = settings.duration_s, settings.window_s
    rss, start_rss = publish_steadily(stream, duration_s, settings.warmup_s)
    published = stream.count
    stream.wait_idle()
    gc.collect()
    end_rss = rss_mib()
    trimmed_rss = trimmed_rss_mib()
    stats = dataclasses.asdict(node.stats)
    return SteadyRun(
        published=published,
        stats=stats,
        rss_trace=rss,
        start_rss=start_rss,
        end_rss=end_rss,
        trimmed_rss=trimmed_rss,
        first=latency_window(stream, settings.warmup_s, settings.warmup_s + window_s),
        last=latency_window(stream, duration_s - window_s, duration_s),
    )


def steady_counts(run: SteadyRun, duration_s: float) -> dict[str, Any]:
    """The frames of the steady phase: published, received, processed, dropped, refused."""
    stats = run.stats
    return {
        'published': run.published,
        'received': stats['received'],
        'processed': stats['processed'],
        'dropped_keep_newest': stats['dropped'],
        'lost_before_the_callback': run.published - stats['received'],
        'refused': stats['rejected'],
        'malformed': stats['malformed'],
        'invalid': stats['invalid'],
        'predicted': stats['predicted'],
        'resets': stats['resets'],
        'processed_hz': stats['processed'] / duration_s,
    }


def realtime_report(
    settings: RealtimeSettings,
    sweeps: list[np.ndarray],
    run: SteadyRun,
    stream: Stream,
    logger: LogRecorder,
    exceptions: list[str],
    fault_records: list[dict[str, Any]],
) -> dict[str, Any]:
    """The report of a real-time soak, less its summary (see ``soak.py``'s docstring)."""
    import torch

    duration_s = settings.duration_s
    return {
        'mode': 'real time',
        'registrar': (
            'CentroidRegistrar (stand-in)'
            if settings.registrar == 'centroid'
            else "the node's default Registrar (packaged weights, default parameters)"
        ),
        'cpu_capability': torch.backends.cpu.get_cpu_capability(),
        'torch_threads': torch.get_num_threads(),
        'load_average_at_end': os.getloadavg(),
        'duration_s': duration_s,
        'rate_hz': settings.rate_hz,
        'warmup_s': settings.warmup_s,
        'window_s': settings.window_s,
        'sweeps': {
            'simulated': settings.num_sweeps,
            'points_mean': float(np.mean([len(s) for s in sweeps])),
        },
        'steady': steady_counts(run, duration_s),
        'rss_mib': {
            'after_warmup': run.start_rss,
            'end': run.end_rss,
            'growth': run.end_rss - run.start_rss,
            'max_during_run': max(r for _, r, _ in run.rss_trace),
            'end_after_malloc_trim': run.trimmed_rss,
        },
        'rss_trace_mib_load': run.rss_trace,
        'latency_per_minute': [
            {'minute': m, **latency_window(stream, 60.0 * m, 60.0 * (m + 1))}
            for m in range(int(duration_s // 60))
        ],
        'latency': {
            'first_window': run.first,
            'last_window': run.last,
            'p95_ratio_last_first': run.last.get('p95_ms', float('nan'))
            / run.first.get('p95_ms', float('nan')),
        },
        'errors_logged': logger.counts.get('error', 0),
        'warnings_logged': logger.counts.get('warning', 0) + logger.counts.get('warn', 0),
        'exceptions': exceptions,
        'faults': fault_records,
    }


def report_summary(report: dict[str, Any]) -> dict[str, Any]:
    """The few figures of a real-time report that ``soak.py`` prints."""
    first, last = report['latency']['first_window'], report['latency']['last_window']
    return {
        'rss_growth_mib': report['rss_mib']['growth'],
        'p95_ms_first_last': [first.get('p95_ms'), last.get('p95_ms')],
        'p95_ratio_last_first': report['latency']['p95_ratio_last_first'],
        'published_received_processed_dropped': [
            report['steady'][k]
            for k in ('published', 'received', 'processed', 'dropped_keep_newest')
        ],
        'exceptions': len(report['exceptions']),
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


def realtime_soak(
    registrar: str,
    duration_min: float,
    rate_hz: float,
    warmup_min: float,
    window_min: float,
    num_sweeps: int,
    faults: bool = True,
) -> dict[str, Any]:
    """The real-time soak (see ``soak.py``'s docstring); returns the report."""
    from rclpy.node import Node

    settings = RealtimeSettings(
        registrar, duration_min * 60, rate_hz, warmup_min * 60, window_min * 60, num_sweeps
    )
    if settings.duration_s < settings.warmup_s + 2 * settings.window_s:
        raise SystemExit('--duration-min must be at least --warmup-min + 2 * --window-min')
    exceptions = collect_thread_exceptions()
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
    capacity = int(settings.duration_s * rate_hz) + 10
    stream = Stream(node, probe, sweeps, rate_hz, capacity)
    executor, thread = spin_in_thread([node, probe], context)
    report: dict[str, Any] = {}
    try:
        stream.wait_for_subscriber()
        run = steady_run(stream, node, settings)
        fault_records = run_faults(stream, logger, context, sweeps, rate_hz) if faults else []
        report = realtime_report(settings, sweeps, run, stream, logger, exceptions, fault_records)
    finally:
        executor.shutdown()
        thread.join(timeout=5.0)
        probe.destroy_node()
        node.destroy_node()
        rclpy.shutdown(context=context)
    report['summary'] = report_summary(report)
    return report
