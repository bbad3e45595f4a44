"""What a replay reports: :class:`ReplaySummary` (``summary.json``), latency and accuracy.

The accuracy is :mod:`ropnet_ros.trajectory`'s ATE (SE(3)-aligned) and RPE (consecutive frames)
against the ground truth, with the plots and the per-frame CSV written next to the summary.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ropnet_core.errors import DatasetError
from ropnet_ros.trajectory import (
    Trajectory,
    absolute_trajectory_error,
    associate,
    plot_errors,
    plot_trajectories,
    relative_pose_error,
    write_tum,
)

__all__ = [
    'BAG_NAME',
    'ERRORS_CSV_NAME',
    'ERRORS_PLOT_NAME',
    'OUTPUT_NAMES',
    'PARAMETERS_NAME',
    'SUMMARY_NAME',
    'TRAJECTORY_PLOT_NAME',
    'TUM_NAME',
    'ReplaySummary',
    'evaluate_trajectory',
    'incomplete_read',
    'latency_stats',
    'to_base',
    'write_outputs',
]

BAG_NAME = 'bag'
TUM_NAME = 'trajectory.tum'
SUMMARY_NAME = 'summary.json'
PARAMETERS_NAME = 'parameters.yaml'
TRAJECTORY_PLOT_NAME = 'trajectory.png'
ERRORS_PLOT_NAME = 'errors.png'
ERRORS_CSV_NAME = 'errors.csv'
OUTPUT_NAMES = (
    BAG_NAME,
    TUM_NAME,
    SUMMARY_NAME,
    PARAMETERS_NAME,
    TRAJECTORY_PLOT_NAME,
    ERRORS_PLOT_NAME,
    ERRORS_CSV_NAME,
)
"""Everything :func:`ropnet_ros.replay.replay` may create inside the output folder."""


@dataclass
class ReplaySummary:
    """What a replay did; written to ``summary.json``.

    Attributes:
        input: the input bag.
        output: the output folder.
        topic: the PointCloud2 topic replayed.
        storage: storage plugin of the output bag.
        messages: PointCloud2 messages read.
        frames: frames the tracker processed (messages - malformed - refused).
        registered: frames registered (status ok).
        invalid: invalid registrations (pose predicted, or kept with prediction off).
        predicted: frames whose pose was predicted with the motion prior (status predicted).
        resets: tracker resets (stamp went backwards).
        reinitialisations: reference changes after too many invalid registrations.
        malformed: messages that are not a readable PointCloud2 (skipped).
        refused: clouds the registrar refused (e.g. too few points; skipped).
        deskewed: frames corrected to their stamp with per-point times.
        time_field: the per-point time field used for deskewing ('' for none).
        base_frame: the frame of the trajectory ('' : the cloud's).
        sensor_to_base: (4, 4) ``T_base_sensor`` as nested lists, None without a base frame.
        latency_s: per-frame processing time (s): ``median``, ``p95``, ``mean``, ``max``.
        frames_per_s: frames processed per second of wall time.
        wall_time_s: duration of the replay (s).
        interrupted: stopped by Ctrl-C; everything written is complete.
        error: why the replay stopped early ('' when it did not).
        ground_truth: accuracy against the ground truth, or None without one.
        parameters: the node parameters used (dotted names).
        files: output name -> path.
    """

    input: str
    output: str
    topic: str
    storage: str
    messages: int = 0
    frames: int = 0
    registered: int = 0
    invalid: int = 0
    predicted: int = 0
    resets: int = 0
    reinitialisations: int = 0
    malformed: int = 0
    refused: int = 0
    deskewed: int = 0
    time_field: str = ''
    base_frame: str = ''
    sensor_to_base: list[list[float]] | None = None
    latency_s: dict[str, float | None] = field(default_factory=dict)
    frames_per_s: float | None = None
    wall_time_s: float = 0.0
    interrupted: bool = False
    error: str = ''
    ground_truth: dict[str, Any] | None = None
    parameters: dict[str, Any] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def latency_stats(latencies: list[float]) -> dict[str, float | None]:
    if not latencies:
        return {'median': None, 'p95': None, 'mean': None, 'max': None}
    values = np.asarray(latencies)
    return {
        'median': float(np.median(values)),
        'p95': float(np.percentile(values, 95)),
        'mean': float(values.mean()),
        'max': float(values.max()),
    }


def _stats_dict(stats: Any) -> dict[str, float | int | None]:
    return {
        key: (_finite_or_none(value) if isinstance(value, float) else value)
        for key, value in dataclasses.asdict(stats).items()
    }


def evaluate_trajectory(
    estimate: Trajectory, truth: Trajectory, source: str, output: Path, files: dict[str, str]
) -> dict[str, Any]:
    index_estimate, index_truth = associate(estimate, truth)
    report: dict[str, Any] = {
        'source': source,
        'poses': len(truth),
        'matched_frames': len(index_estimate),
    }
    if len(index_estimate) < 2:
        report['note'] = 'fewer than two frames matched the ground truth stamps (10 ms)'
        plot_trajectories(output / TRAJECTORY_PLOT_NAME, estimate, None, 'estimate')
        files['trajectory_plot'] = str(output / TRAJECTORY_PLOT_NAME)
        return report
    matched_estimate = estimate.subset(index_estimate)
    matched_truth = truth.subset(index_truth)
    ate = absolute_trajectory_error(matched_estimate, matched_truth)
    rpe = relative_pose_error(matched_estimate, matched_truth)
    report.update(
        {
            'ate_m': _stats_dict(ate.stats),
            'rpe_translation_m': _stats_dict(rpe.translation),
            'rpe_rotation_deg': _stats_dict(rpe.rotation),
            'alignment': 'SE(3) Umeyama on positions',
        }
    )
    title = f'ATE rmse {ate.stats.rmse:.4g} m'
    plot_trajectories(output / TRAJECTORY_PLOT_NAME, ate.aligned, matched_truth, title)
    plot_errors(output / ERRORS_PLOT_NAME, ate, rpe, title)
    rows = ['stamp_ns,ate_m,rpe_translation_m,rpe_rotation_deg']
    for index, stamp in enumerate(ate.stamps_ns):
        rpe_t = rpe.translation_errors_m[index - 1] if index else float('nan')
        rpe_r = rpe.rotation_errors_deg[index - 1] if index else float('nan')
        rows.append(f'{stamp},{ate.errors_m[index]:.9g},{rpe_t:.9g},{rpe_r:.9g}')
    (output / ERRORS_CSV_NAME).write_text('\n'.join(rows) + '\n', encoding='utf-8')
    files.update(
        trajectory_plot=str(output / TRAJECTORY_PLOT_NAME),
        errors_plot=str(output / ERRORS_PLOT_NAME),
        errors_csv=str(output / ERRORS_CSV_NAME),
    )
    return report


def to_base(truth: Trajectory, T_base_sensor: np.ndarray | None) -> Trajectory:
    """Sensor poses ``T_world_sensor`` as base poses ``T_world_sensor @ X^-1``."""
    if T_base_sensor is None:
        return truth
    return Trajectory(truth.stamps_ns, truth.poses @ np.linalg.inv(T_base_sensor))


def incomplete_read(
    summary: ReplaySummary, num_messages: int, input_path: Path
) -> DatasetError | None:
    """Why a replay that read to the end still failed: messages lost to damage the reader
    passes over silently, or a topic none of whose messages is a PointCloud2."""
    if summary.interrupted:
        return None
    if summary.messages < num_messages:
        return DatasetError(
            f'the bag {input_path} is damaged: it declares {num_messages} '
            f'messages on {summary.topic} but only {summary.messages} could be '
            'read'
        )
    if summary.messages and summary.malformed == summary.messages:
        return DatasetError(
            f'none of the {summary.messages} messages on {summary.topic} of '
            f'{input_path} is a readable PointCloud2 (mislabelled topic?)'
        )
    return None


def write_outputs(
    output: Path,
    summary: ReplaySummary,
    estimate: Trajectory,
    truth: Trajectory | None,
    truth_source: str,
    parameters_yaml: str,
    failure: DatasetError | None,
) -> None:
    """Write the TUM trajectory, the parameters, the accuracy and ``summary.json``.

    Args:
        output: the output folder (its bag is already written).
        summary: the replay's summary; its ``files`` and ``ground_truth`` are filled in.
        estimate: the replayed trajectory.
        truth: the ground truth of the same frame as ``estimate``, or None.
        truth_source: where the ground truth came from.
        parameters_yaml: the parameters used, in the node's format.
        failure: why the replay stopped early, or None (named in the error below).

    Raises:
        DatasetError: a file cannot be written; the message says what the bag holds.
    """
    bag_path = output / BAG_NAME
    try:
        write_tum(output / TUM_NAME, estimate)
        (output / PARAMETERS_NAME).write_text(parameters_yaml, encoding='utf-8')
        summary.files = {
            'bag': str(bag_path),
            'trajectory': str(output / TUM_NAME),
            'summary': str(output / SUMMARY_NAME),
            'parameters': str(output / PARAMETERS_NAME),
        }
        if truth is not None:
            summary.ground_truth = evaluate_trajectory(
                estimate, truth, truth_source, output, summary.files
            )
        elif len(estimate):
            plot_trajectories(output / TRAJECTORY_PLOT_NAME, estimate, None, 'estimate')
            summary.files['trajectory_plot'] = str(output / TRAJECTORY_PLOT_NAME)
        (output / SUMMARY_NAME).write_text(
            json.dumps(dataclasses.asdict(summary), indent=2) + '\n', encoding='utf-8'
        )
    except OSError as err:
        raise DatasetError(
            f'cannot write the outputs in {output}: {err}; the bag {bag_path} '
            f'holds the {summary.frames} frames replayed'
            + (f' ({failure})' if failure is not None else '')
        ) from err
