"""Does the trajectory keep going through bad frames? ATE with 10 % of the frames dropped or
corrupted, predicting tracker against the one that holds the pose.

For each scene (the simulator's ``turntable`` and ``street``) and seed the script simulates a
sequence at 10 Hz (:func:`ropnet_ros.simulate.simulate_frames`) and replaces ``--bad`` of its
frames (never the first two), in turn by a frame that never arrives (dropped), an empty cloud
(refused by ``prepare``) and garbage far from anything (an invalid registration). It tracks
the sequence twice with :class:`ropnet_ros.odometry.FrameTracker` and the registrar and tracker
of the node's parameters (``--params FILE`` as ``ropnet-replay``'s, else the defaults: the
packaged checkpoint; ``--icp-double``: the point-to-point ICP double of
``test/prior_icp_double.py`` instead of the registrar): as configured, predicting an invalid
frame with the motion prior, and with ``predict_on_invalid=False``, which holds the pose (the
frozen-pose behaviour). The ATE (RMSE, rigidly aligned) is over every frame a pose was
published for, against the simulator's ground truth; the ratio predicted / held is the figure.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_dropped_frames.py [--scenes turntable,street]
        [--seeds 0,1,2] [--frames 40] [--bad 0.1] [--params config/lidar.yaml]
        [--icp-double] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from bench_nees import make_registrar

from ropnet_core.errors import InputError, RopnetError
from ropnet_ros.odometry import FrameTracker, TrackerConfig
from ropnet_ros.params import build_registrar, tracker_config
from ropnet_ros.replay import load_parameters
from ropnet_ros.scenes import make_scenario
from ropnet_ros.simulate import simulate_frames
from ropnet_ros.trajectory import Trajectory, absolute_trajectory_error

KINDS = ('dropped', 'empty', 'garbage')
"""How a bad frame is bad, in the order they are dealt out."""


@dataclass(frozen=True)
class Run:
    """One sequence tracked by one tracker.

    Attributes:
        scene: scene name.
        seed: simulation seed.
        tracker: ``'predict'`` (the defaults) or ``'hold'`` (``predict_on_invalid=False``).
        ate_m: ATE RMSE over the published poses (m).
        published: frames a pose was published for.
        statuses: every frame's status ('-' dropped, 'r' refused, else the status' initial).
        seconds: wall time of the tracking.
    """

    scene: str
    seed: int
    tracker: str
    ate_m: float
    published: int
    statuses: str
    seconds: float


def bad_frames(num_frames: int, fraction: float, seed: int) -> dict[int, str]:
    """``{frame index: kind}`` of ``fraction`` of the frames (never the first two)."""
    rng = np.random.default_rng(seed)
    count = round(fraction * num_frames)
    chosen = np.sort(rng.choice(np.arange(2, num_frames), count, replace=False))
    return {int(i): KINDS[k % len(KINDS)] for k, i in enumerate(chosen)}


def track(
    registrar: Any,
    config: TrackerConfig,
    scene: str,
    seed: int,
    frames: int,
    bad: dict[int, str],
    hold: bool,
) -> Run:
    """Track one corrupted sequence; the pose of every processed frame against the truth."""
    scenario = make_scenario(scene, seed=seed, duration_s=frames / 10.0 + 1.0)
    config = dataclasses.replace(config, predict_on_invalid=config.predict_on_invalid and not hold)
    tracker = FrameTracker(registrar, config)
    rng = np.random.default_rng([seed, 7])
    stamps, poses, truth, statuses = [], [], [], []
    start = time.perf_counter()
    for index, frame in enumerate(simulate_frames(scenario, frames, seed=seed)):
        kind = bad.get(index)
        if kind == 'dropped':
            statuses.append('-')
            continue
        points = frame.points
        if kind == 'empty':
            points = np.zeros((0, 3))
        elif kind == 'garbage':
            points = rng.uniform(-20.0, 20.0, (2000, 3)) + 100.0
        try:
            result = tracker.process(points, frame.stamp_ns)
        except InputError:
            statuses.append('r')
            continue
        statuses.append(result.status.value[0])
        stamps.append(frame.stamp_ns)
        poses.append(result.T_odom_current)
        truth.append(frame.T_world_sensor)
    seconds = time.perf_counter() - start
    stamps_ns = np.array(stamps, dtype=np.int64)
    ate = absolute_trajectory_error(
        Trajectory(stamps_ns, np.array(poses)), Trajectory(stamps_ns, np.array(truth))
    )
    tracker_name = 'hold' if hold else 'predict'
    return Run(
        scene, seed, tracker_name, float(ate.stats.rmse), len(stamps), ''.join(statuses), seconds
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--scenes', default='turntable,street')
    parser.add_argument('--seeds', default='0,1,2', help='comma separated')
    parser.add_argument('--frames', type=int, default=40)
    parser.add_argument('--bad', type=float, default=0.1, help='fraction of bad frames')
    parser.add_argument('--params', help='node parameter YAML (as ropnet-replay --params)')
    parser.add_argument('--icp-double', action='store_true')
    parser.add_argument('--json', type=Path, default=None)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not 0.0 <= args.bad < 1.0 or args.frames < 3:
        print('error: --bad must be in [0, 1) and --frames at least 3', file=sys.stderr)
        return 2
    try:
        settings = load_parameters(args.params)
        config = tracker_config(settings)
        registrar = make_registrar(True, None) if args.icp_double else build_registrar(settings)
    except RopnetError as err:
        print(f'bench_dropped_frames: {err}', file=sys.stderr)
        return 2
    if not config.predict_on_invalid:
        print('note: these parameters hold the pose on an invalid frame (both runs alike)')
    rows: list[dict] = []
    for scene in [s for s in args.scenes.split(',') if s]:
        for seed in [int(s) for s in args.seeds.split(',') if s]:
            bad = bad_frames(args.frames, args.bad, seed)
            predict, hold = (
                track(registrar, config, scene, seed, args.frames, bad, held)
                for held in (False, True)
            )
            ratio = predict.ate_m / hold.ate_m if hold.ate_m > 0 else float('nan')
            print(
                f'{scene:9s} seed {seed}: ATE predict {predict.ate_m * 1e3:8.2f} mm, hold '
                f'{hold.ate_m * 1e3:8.2f} mm, ratio {ratio:.3f} | {predict.statuses} / '
                f'{hold.statuses} ({predict.seconds + hold.seconds:.0f} s)',
                flush=True,
            )
            rows.append({'predict': asdict(predict), 'hold': asdict(hold), 'ratio': ratio})
    ratios = [row['ratio'] for row in rows]
    print(f'ratio predict / hold: mean {np.mean(ratios):.3f}, worst {np.max(ratios):.3f}')
    if args.json is not None:
        registrar_name = 'icp_double' if args.icp_double else 'Registrar'
        record = {'registrar': registrar_name, 'params': args.params, 'bad': args.bad}
        args.json.write_text(json.dumps({**record, 'runs': rows}, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
