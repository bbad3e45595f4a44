"""The command line of ``ropnet-replay`` / ``bag_replay``: its parser and its report line."""

from __future__ import annotations

import argparse
from pathlib import Path

from ropnet_ros.replay_summary import ReplaySummary

__all__ = ['STORAGES', 'build_parser', 'summary_line']

STORAGES = ('sqlite3', 'mcap')


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Replay a rosbag2 (sqlite3 or mcap) or a ROS 1 bag through register_node's "
        'frame-to-frame tracking offline, without ROS: every PointCloud2 frame is registered and '
        "the node's outputs, a TUM trajectory, a JSON summary and (with ground "
        'truth) ATE/RPE and plots are written under --output.',
    )
    parser.add_argument(
        'input', type=Path, help='rosbag2 folder, a .db3 / .mcap file or a ROS 1 .bag'
    )
    parser.add_argument('--output', type=Path, required=True, help='output folder')
    parser.add_argument('--topic', help='PointCloud2 topic (default: the only one)')
    parser.add_argument(
        '--params', type=Path, help='node parameter YAML (register_node: ros__parameters: ...)'
    )
    parser.add_argument(
        '--storage', choices=STORAGES, help="storage of the output bag (default: the input's)"
    )
    parser.add_argument('--ground-truth', type=Path, help='TUM file of the true sensor poses')
    parser.add_argument(
        '--ground-truth-topic',
        help='Odometry or TFMessage topic of the input bag with the true poses '
        '(default: an Odometry topic named like ground_truth)',
    )
    parser.add_argument(
        '--ground-truth-frame', help='child frame of a TF ground truth (default: the cloud frame)'
    )
    parser.add_argument(
        '--overwrite',
        action='store_true',
        help='replace the outputs of an earlier replay in --output',
    )
    parser.add_argument(
        '--sensor-to-base',
        metavar='"X Y Z ROLL PITCH YAW"',
        help='T_base_sensor of the cloud frame (m, rad; or "x y z qx qy qz qw"): the trajectory '
        "is the base's (base_frame, default base_link); replaces frames.sensor_to_base",
    )
    parser.add_argument(
        '--no-deskew',
        action='store_true',
        help='register clouds as measured even when they have per-point times',
    )
    parser.add_argument(
        '--no-progress',
        action='store_true',
        help='hide the progress bar (it is shown only on a terminal anyway)',
    )
    return parser


def summary_line(summary: ReplaySummary) -> str:
    """The one line the CLI prints after a replay: frames, latency and accuracy."""
    latency = summary.latency_s.get('median')
    line = (
        f'{summary.frames} frames ({summary.registered} registered, {summary.invalid} '
        f'invalid, {summary.resets} resets) -> {summary.output}'
    )
    if latency is not None:
        line += f'; latency median {latency * 1e3:.1f} ms'
    truth = summary.ground_truth or {}
    if 'ate_m' in truth:
        line += (
            f'; ATE rmse {truth["ate_m"]["rmse"]:.4g} m, RPE '
            f'{truth["rpe_translation_m"]["rmse"]:.4g} m / '
            f'{truth["rpe_rotation_deg"]["rmse"]:.4g} deg'
        )
    return line
