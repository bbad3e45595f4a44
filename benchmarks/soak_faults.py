"""The faults of the real-time soak: faulty sweeps published on a live stream and a node started
with a damaged checkpoint; for each, what the node logged and reported, and how long until a
good sweep registered again.

Used by ``soak_realtime.py``.
"""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.context import Context
from sensor_msgs.msg import PointCloud2
from soak_stream import (
    RECOVERY_TIMEOUT_S,
    LogRecorder,
    Stream,
    spin_in_thread,
    status_record,
    sweep_message,
)

from ropnet_ros.register_node import RegisterNode

STREAM_FAULTS = (
    'nan_inf_points',
    'all_non_finite',
    'empty',
    'no_return',
    'stamp_backwards',
    'frame_id',
    'field_layout',
)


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


def default_start(context: Context, overrides: list[Any]) -> str:
    """How a node started with the default parameters (``checkpoint_retry_s`` 5 s) meets the
    damaged checkpoint: it should start, refuse clouds and say so in its diagnostics."""
    from ropnet_core.errors import RopnetError

    try:
        node = RegisterNode(
            context=context, namespace='/soak_default_start', parameter_overrides=overrides
        )
    except RopnetError as err:
        return f'raised {type(err).__name__}: {err}'
    try:
        status = status_record(node.diagnostic_status())
    finally:
        node.destroy_node()
    return f'started; diagnostics {status["level"]}: {status["message"]}'


def clouds_while_unavailable(
    node: RegisterNode, stream: Stream, logger: LogRecorder, record: dict[str, Any]
) -> None:
    """Three good sweeps published while the registrar could not be loaded; what the node made
    of them goes into ``record``."""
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


def recovery_after_replacing(
    node: RegisterNode,
    stream: Stream,
    logger: LogRecorder,
    packaged: Path,
    path: Path,
    record: dict[str, Any],
) -> None:
    """Replace the damaged file by the packaged weights, wait for the node to load them, then
    good sweeps until one registers; the figures go into ``record``."""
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


def checkpoint_fault(context: Context, sweeps: list[np.ndarray], rate_hz: float) -> dict[str, Any]:
    """A second node started with a damaged checkpoint: by default, then with a retry period;
    the file is replaced by the packaged weights while it runs."""
    import tempfile

    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from ropnet_core.checkpoint import default_checkpoint_path

    packaged = default_checkpoint_path()
    folder = Path(tempfile.mkdtemp(prefix='soak_checkpoint_'))
    path = folder / 'model.pt'
    path.write_bytes(packaged.read_bytes()[:4096])  # truncated, as an interrupted copy leaves it
    overrides = [Parameter('checkpoint', value=str(path))]
    record: dict[str, Any] = {'fault': 'checkpoint', 'file': 'the packaged weights cut to 4 KiB'}
    record['default_start'] = default_start(context, overrides)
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
        stream.wait_for_subscriber()
        record['registrar_retry_s'] = retry_s
        record['diagnostics_at_start'] = status_record(node.diagnostic_status())
        record['start_error'] = node.stats.registrar_error
        clouds_while_unavailable(node, stream, logger, record)
        recovery_after_replacing(node, stream, logger, packaged, path, record)
    finally:
        executor.shutdown()
        thread.join(timeout=5.0)
        probe.destroy_node()
        node.destroy_node()
        shutil.rmtree(folder, ignore_errors=True)
    return record


def run_faults(
    stream: Stream,
    logger: LogRecorder,
    context: Context,
    sweeps: list[np.ndarray],
    rate_hz: float,
) -> list[dict[str, Any]]:
    """Every stream fault one after the other on the live stream, then the checkpoint fault;
    each stream fault's outcome is also printed on stderr as it ends."""
    records = []
    for name in STREAM_FAULTS:
        records.append(run_fault(name, stream, logger))
        print(f'fault {name}: {records[-1]["outcome"]}', file=sys.stderr, flush=True)
    records.append(checkpoint_fault(context, sweeps, rate_hz))
    return records
