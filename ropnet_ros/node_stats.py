"""ROS-free bookkeeping of ``register_node``: its counters and the content of its diagnostics.

The node builds the ``diagnostic_msgs/DiagnosticStatus`` from :func:`diagnostic_values` and
:func:`diagnostic_summary`; :class:`StreamWatch` notices a cloud stream that changes its frame or
its field layout. Nothing here imports ROS.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from ropnet_ros.odometry import FrameTracker, TrackResult

__all__ = [
    'DiagnosticLevel',
    'NodeStats',
    'StreamWatch',
    'diagnostic_summary',
    'diagnostic_values',
    'field_layout',
    'input_rate_hz',
    'record_fault',
    'record_frame',
]


class DiagnosticLevel(IntEnum):
    """Levels of ``diagnostic_msgs/DiagnosticStatus`` (the same numbers)."""

    OK = 0
    WARN = 1
    ERROR = 2


@dataclass
class NodeStats:
    """Counters and last values reported on ``/diagnostics``."""

    received: int = 0
    processed: int = 0
    dropped: int = 0
    malformed: int = 0
    rejected: int = 0
    invalid: int = 0
    predicted: int = 0
    """Frames whose pose was predicted with the motion prior (invalid registrations)."""
    resets: int = 0
    reinitialisations: int = 0
    prior_starts: int = 0
    """Registrations refined from the motion prior rather than the network's estimate."""
    deskewed: int = 0
    """Frames corrected to their stamp with per-point times."""
    points_in: int = 0
    points_used: int = 0
    fitness: float = float('nan')
    inlier_rmse: float = float('nan')
    processing_s: float = float('nan')
    latency_s: float = float('nan')
    last_status: str = ''
    last_reason: str = ''
    last_fault: str = ''
    """The last fault of the input stream: a refused cloud, a stamp going backwards, a frame or
    field layout change."""
    faults_in_row: int = 0
    """Faults since the last frame the tracker took (cleared by :func:`record_frame`)."""
    registrar_error: str = ''
    """Why no registrar could be built ('' once one is); clouds are refused meanwhile."""
    cloud_frame: str = ''
    field_layout: str = ''


def record_frame(
    stats: NodeStats,
    tracker: FrameTracker,
    result: TrackResult,
    points: tuple[int, int],
    processing_s: float,
    latency_s: float,
) -> None:
    """Count one tracked frame in ``stats`` (the caller holds the node's state lock).

    Args:
        stats: the node's counters, updated in place.
        tracker: the node's tracker (its counts since the start are copied).
        result: the frame's result.
        points: points in the message (height * width) and points used.
        processing_s: seconds from the start of processing to now.
        latency_s: seconds from reception to now.
    """
    stats.processed += 1
    stats.faults_in_row = 0
    stats.points_in, stats.points_used = points
    stats.invalid = tracker.num_invalid
    stats.predicted = tracker.num_predicted
    stats.resets = tracker.num_resets
    stats.reinitialisations = tracker.num_reinitialisations
    stats.processing_s = processing_s
    stats.latency_s = latency_s
    stats.last_status = result.status.value
    stats.last_reason = result.reason
    stats.deskewed = tracker.num_deskewed
    if result.registration is not None:
        stats.fitness = float(result.registration.fitness)
        stats.inlier_rmse = float(result.registration.inlier_rmse)
        # ``start`` is the Registrar's; registrars without it never use a prior.
        stats.prior_starts += getattr(result.registration, 'start', '') == 'initial'


def record_fault(stats: NodeStats, fault: str) -> None:
    """Count a fault of the input stream (the caller holds the node's state lock)."""
    stats.last_fault = fault
    stats.faults_in_row += 1


def field_layout(msg: Any) -> str:
    """A PointCloud2's field layout as text: ``'x:0:f4 y:4:f4 z:8:f4 / 16 B'``.

    Compared between messages to notice a driver that changes its layout mid-stream.
    """
    names = {1: 'i1', 2: 'u1', 3: 'i2', 4: 'u2', 5: 'i4', 6: 'u4', 7: 'f4', 8: 'f8'}
    fields = ' '.join(
        f'{f.name}:{f.offset}:{names.get(f.datatype, f.datatype)}'
        + (f'x{f.count}' if f.count != 1 else '')
        for f in msg.fields
    )
    order = ' big-endian' if msg.is_bigendian else ''
    return f'{fields} / {msg.point_step} B{order}'


class StreamWatch:
    """Notices a cloud stream that changes its ``frame_id`` or its field layout.

    :meth:`changes` returns a sentence per change since the last message (none for the first).
    """

    def __init__(self) -> None:
        self.frame_id: str | None = None
        self.layout: str | None = None

    def changes(self, msg: Any) -> list[str]:
        """What changed from the last message to ``msg`` (a well-formed PointCloud2)."""
        frame_id, layout = str(msg.header.frame_id), field_layout(msg)
        found = []
        if self.frame_id is not None and frame_id != self.frame_id:
            found.append(
                f'cloud frame changed from {self.frame_id!r} to {frame_id!r}: registering on '
                'as the same sensor; the extrinsic is looked up again'
            )
        if self.layout is not None and layout != self.layout:
            found.append(f'PointCloud2 field layout changed from [{self.layout}] to [{layout}]')
        self.frame_id, self.layout = frame_id, layout
        return found


def input_rate_hz(arrivals: Sequence[float]) -> float:
    """Arrival rate (Hz) over monotonic arrival times (s); NaN with fewer than two."""
    if len(arrivals) < 2 or arrivals[-1] <= arrivals[0]:
        return float('nan')
    return (len(arrivals) - 1) / (arrivals[-1] - arrivals[0])


def diagnostic_values(stats: NodeStats, rate_hz: float, tracker: FrameTracker) -> dict[str, str]:
    """The key/value pairs of the node's diagnostic status, in display order."""
    return {
        'input rate (Hz)': f'{rate_hz:.3f}',
        'latency (s)': f'{stats.latency_s:.4f}',
        'processing time (s)': f'{stats.processing_s:.4f}',
        'points in': str(stats.points_in),
        'points used': str(stats.points_used),
        'fitness': f'{stats.fitness:.4f}',
        'inlier rmse (m)': f'{stats.inlier_rmse:.4f}',
        'frames received': str(stats.received),
        'frames processed': str(stats.processed),
        'frames dropped': str(stats.dropped),
        'malformed messages': str(stats.malformed),
        'refused clouds': str(stats.rejected),
        'invalid registrations': str(stats.invalid),
        'invalid in a row': str(tracker.num_invalid_in_row),
        'predicted frames': str(stats.predicted),
        'predicted in a row': str(tracker.num_predicted_in_row),
        'degenerate frames (partly predicted)': str(tracker.num_degenerate),
        'resets': str(stats.resets),
        're-initialisations': str(stats.reinitialisations),
        'refined from motion prior': str(stats.prior_starts),
        'frames deskewed': str(stats.deskewed),
        'last status': stats.last_status,
        'input faults in a row': str(stats.faults_in_row),
        'last fault': stats.last_fault,
        'cloud frame': stats.cloud_frame,
        'field layout': stats.field_layout,
        'registrar': stats.registrar_error or 'ready',
    }


def diagnostic_summary(stats: NodeStats, tracker: FrameTracker) -> tuple[DiagnosticLevel, str]:
    """``(level, message)`` of the node's diagnostic status: OK while tracking, WARN while
    predicting or while the input is faulty (until the tracker takes a frame again), ERROR
    without a registrar."""
    if stats.registrar_error:
        return DiagnosticLevel.ERROR, (
            f'no registrar, clouds are not registered: {stats.registrar_error}'
        )
    if tracker.num_predicted_in_row > 0:
        return DiagnosticLevel.WARN, f'pose predicted (invalid registration: {stats.last_reason})'
    if tracker.num_invalid_in_row > 0:
        return DiagnosticLevel.WARN, f'invalid registration: {stats.last_reason}'
    if stats.faults_in_row:
        return DiagnosticLevel.WARN, f'input fault: {stats.last_fault}'
    if stats.processed == 0:
        return DiagnosticLevel.WARN, 'waiting for point clouds'
    return DiagnosticLevel.OK, 'tracking'
