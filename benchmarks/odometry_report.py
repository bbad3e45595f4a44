"""Scores and tables of ``bench_odometry.py``: ATE and RPE of a trajectory against the ground
truth (with ``evo`` as a cross-check where it imports), per-frame times, and the report as
markdown.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np
from odometry_methods import SMALL_GICP_TYPES, MethodRun, import_module

from ropnet_core.errors import InputError
from ropnet_ros.trajectory import (
    Trajectory,
    absolute_trajectory_error,
    associate,
    relative_pose_error,
)

LABELS = {
    'ropnet_tracker': 'ROPNet (tracker, in memory)',
    'ropnet': 'ROPNet (replay)',
    'kiss_icp': 'KISS-ICP',
    'kiss_icp_at_stamps': 'KISS-ICP at the stamps',
    'open3d_icp': 'Open3D p2plane ICP',
    'small_gicp_plane': 'small_gicp p2plane ICP, frame to frame',
    'small_gicp_gicp': 'small_gicp GICP, frame to frame',
}


# ---------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------


def score(estimate: Trajectory, truth: Trajectory) -> dict[str, Any]:
    """ATE / RPE (delta 1 frame) of ``estimate`` with :mod:`ropnet_ros.trajectory`."""
    index_estimate, index_truth = associate(estimate, truth)
    if len(index_estimate) < 2:
        raise InputError(f'only {len(index_estimate)} poses matched the ground truth')
    matched, reference = estimate.subset(index_estimate), truth.subset(index_truth)
    ate = absolute_trajectory_error(matched, reference)
    rpe = relative_pose_error(matched, reference)
    return {
        'matched_frames': len(index_estimate),
        'ate_m': asdict(ate.stats),
        'rpe_translation_m': asdict(rpe.translation),
        'rpe_rotation_deg': asdict(rpe.rotation),
    }


def score_evo(estimate: Trajectory, truth: Trajectory) -> dict[str, float]:
    """The same RMSEs with ``evo`` (SE(3) Umeyama alignment, RPE over consecutive frames).

    Raises:
        ImportError: evo is missing or broken.
    """
    import copy

    metrics = import_module('evo.core.metrics')
    evo_trajectory = import_module('evo.core.trajectory')
    index_estimate, index_truth = associate(estimate, truth)

    def evo_poses(trajectory: Trajectory, indices: np.ndarray) -> Any:
        return evo_trajectory.PoseTrajectory3D(
            poses_se3=list(trajectory.poses[indices]),
            timestamps=trajectory.stamps_ns[indices] * 1e-9,
        )

    est, ref = evo_poses(estimate, index_estimate), evo_poses(truth, index_truth)
    aligned = copy.deepcopy(est)
    aligned.align(ref, correct_scale=False)
    rmse = metrics.StatisticsType.rmse
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, aligned))
    figures = {'ate_rmse_m': float(ape.get_statistic(rmse))}
    for key, relation in (
        ('rpe_translation_rmse_m', metrics.PoseRelation.translation_part),
        ('rpe_rotation_rmse_deg', metrics.PoseRelation.rotation_angle_deg),
    ):
        rpe = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((ref, est))
        figures[key] = float(rpe.get_statistic(rmse))
    return figures


def evaluate(name: str, run: MethodRun, truth: Trajectory, frames: int) -> dict[str, Any]:
    """The row of one method: metrics, evo cross-check, frames/s."""
    row: dict[str, Any] = {
        'method': name,
        'available': True,
        'frames': frames,
        'seconds': run.seconds,
        'frames_per_s': frames / run.seconds if run.seconds > 0 else None,
    }
    row.update(score(run.trajectory, truth))
    try:
        row['evo'] = score_evo(run.trajectory, truth)
    except ImportError as err:
        row['evo'] = {'error': str(err)}
    return row


def frame_times(run: MethodRun) -> dict[str, float]:
    """Median, p95 and max of the per-frame times (ms), the first frame left out."""
    ms = 1e3 * np.asarray(run.frame_seconds[1:])
    return {
        'median_ms': float(np.median(ms)),
        'p95_ms': float(np.percentile(ms, 95)),
        'max_ms': float(ms.max()),
    }


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------


def timing_lines(report: dict[str, Any]) -> list[str]:
    """Markdown table of the per-sweep times of the rounds (rolling-shutter mode)."""
    rounds = report.get('rounds', [])
    peers = [name for name in SMALL_GICP_TYPES if rounds and name in rounds[0]]
    header = (
        '| round | ROPNet tracker median / p95 (ms) | KISS-ICP median / p95 (ms) | '
        + ''.join(f'{LABELS[name]} median / p95 (ms) | ' for name in peers)
        + 'ROPNet / KISS-ICP median / p95 | load average |'
    )
    lines = [header, '|---|---|---|' + '---|' * len(peers) + '---|---|']
    for index, row in enumerate(rounds):
        cells = [row['ropnet_tracker'], row['kiss_icp'], *(row[name] for name in peers)]
        times = ''.join(f'{c["median_ms"]:.1f} / {c["p95_ms"]:.1f} | ' for c in cells)
        lines.append(
            f'| {index} | {times}'
            f'{row["ratio_median"]:.2f} / {row["ratio_p95"]:.2f} | '
            f'{row["load_average_start"]:.1f}-{row["load_average_end"]:.1f} |'
        )
    return lines


def number(value: float | None, digits: int = 4) -> str:
    """``value`` with ``digits`` significant digits; '-' for None."""
    return '-' if value is None else f'{value:.{digits}g}'


def table_lines(report: dict[str, Any]) -> list[str]:
    """Markdown table of one scene."""
    title = (
        f'### {report["scene"]} ({report["frames"]} frames, '
        f'{report["points_per_frame"]:.0f} points per frame)'
    )
    header = (
        '| method | ATE RMSE (m) | RPE trans RMSE (m) | RPE rot RMSE (deg) | frames/s | '
        'evo ATE / RPE t / RPE r |'
    )
    lines = [title, '', header, '|---|---|---|---|---|---|']
    for row in report['rows']:
        label = LABELS[row['method']]
        if not row['available']:
            error = str(row['error']).replace('|', '/')
            lines.append(f'| {label} | unavailable: {error} | | | | |')
            continue
        evo = row.get('evo', {})
        evo_text = (
            f'{number(evo["ate_rmse_m"])} / {number(evo["rpe_translation_rmse_m"])} / '
            f'{number(evo["rpe_rotation_rmse_deg"])}'
            if 'ate_rmse_m' in evo
            else 'evo unavailable'
        )
        lines.append(
            f'| {label} | {number(row["ate_m"]["rmse"])} | '
            f'{number(row["rpe_translation_m"]["rmse"])} | '
            f'{number(row["rpe_rotation_deg"]["rmse"])} | {number(row["frames_per_s"], 3)} | '
            f'{evo_text} |'
        )
    ropnet = next((r for r in report['rows'] if r['method'] == 'ropnet' and r['available']), None)
    if report.get('rounds'):
        lines += ['', *timing_lines(report)]
    elif ropnet is not None:
        note = (
            f'ROPNet: {ropnet["registered"]} registered, {ropnet["invalid"]} invalid, '
            f'{ropnet["reinitialisations"]} re-initialisations; latency median '
            f'{number(1e3 * (ropnet["latency_s"]["median"] or 0.0))} ms.'
        )
        lines += ['', note]
    return lines


def markdown(results: dict[str, Any]) -> str:
    """The whole report as markdown."""
    changed = ', '.join(f'{k}={v}' for k, v in results.get('overrides', {}).items())
    params = results.get('params_file') or 'defaults'
    intro = (
        f'Checkpoint: {results["checkpoint"]}; node parameters: {params}'
        f'{", " + changed if changed else ""}; {results["threads"]} thread(s) per method '
        f'(OMP_WAIT_POLICY {results.get("omp_wait_policy")}), CPU '
        f'{results.get("cpu_capability")}; load average {results["load_average_start"]:.1f} '
        f'on {results["cpus"]} CPUs. '
        'ATE after SE(3) Umeyama alignment; RPE over consecutive frames. Frames/s: ROPNet '
        'the replay (read, register, write the output bag), the baselines their per-frame '
        'calls.'
    )
    lines = ['## Odometry on the simulated scenes', '', intro, '']
    for report in results['scenes']:
        lines += table_lines(report) + ['']
    return '\n'.join(lines)
