"""ROS-free bookkeeping of ``register_node``: its counters and the content of its diagnostics.

The node builds the ``diagnostic_msgs/DiagnosticStatus`` from :func:`diagnostic_values` and
:func:`diagnostic_summary`; nothing here imports ROS.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from ropnet_ros.odometry import FrameTracker, TrackResult

__all__ = ['NodeStats', 'diagnostic_summary', 'diagnostic_values', 'input_rate_hz', 'record_frame']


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
    }


def diagnostic_summary(stats: NodeStats, tracker: FrameTracker) -> tuple[bool, str]:
    """``(warn, message)`` of the node's diagnostic status: OK while tracking."""
    if stats.processed == 0:
        return True, 'waiting for point clouds'
    if tracker.num_predicted_in_row > 0:
        return True, f'pose predicted (invalid registration: {stats.last_reason})'
    if tracker.num_invalid_in_row > 0:
        return True, f'invalid registration: {stats.last_reason}'
    return False, 'tracking'
