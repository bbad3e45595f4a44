"""Is the odometry covariance consistent? NEES of the relative poses on simulated sequences.

For each scene (the simulator's ``turntable`` and ``street``) and seed the script simulates a
sequence with :func:`ropnet_ros.simulate.simulate_frames`, tracks it with
:class:`ropnet_ros.odometry.FrameTracker` and the default :class:`ropnet_core.registration.
Registrar` (the packaged checkpoint; ``--icp-double``: the point-to-point ICP double of
``test/prior_icp_double.py`` instead) and, for every registered frame, compares the relative
pose with the ground truth:

* the error ``e = log(T_gt^-1 @ T_est)`` (6,), ``[v (m), w (rad)]``, the right twist of the
  current frame in which :attr:`TrackResult.relative_covariance` is expressed;
* its normalised estimation error squared ``NEES = e^T C^-1 e``; for a consistent 6-DoF
  covariance its mean is 6 (a chi-square with 6 degrees of freedom).

A registration that missed the motion (translation error above half the true step and above
2 cm, or rotation error above 2 deg: stuck at the previous pose, a symmetric scene's wrong
minimum) is reported valid by the registrar but is no Gaussian error that a covariance could
describe; such frames are counted (``missed``) and the mean is given with and without them.

``--residual-scale`` and ``--floor-ratio`` score the covariance of
:func:`ropnet_ros.odometry_covariance.relative_covariance` with other constants than the
package's (computed from each registration; the tracker itself is unchanged).

``--tune-seed S`` first runs seed ``S`` of each scene at ``covariance_scale`` 1 and sets the
scale to the mean of their NEES (without missed frames) over 6 (one global factor: ``C`` scales
as ``1 / NEES``), then reports the other seeds with it. Never tune on a reported seed.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_nees.py [--scenes turntable,street]
        [--seeds 0,1] [--frames 20] [--tune-seed 100] [--covariance-scale 1.0]
        [--icp-double] [--checkpoint PATH] [--residual-scale S] [--floor-ratio F]
        [--json OUT.json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ropnet_core.errors import InputError
from ropnet_ros.messages import se3_log
from ropnet_ros.odometry import FrameTracker, TrackerConfig, TrackStatus
from ropnet_ros.odometry_covariance import FLOOR_RATIO, RESIDUAL_SCALE, relative_covariance
from ropnet_ros.scenes import make_scenario
from ropnet_ros.simulate import simulate_frames

CHI2_6_95 = (1.237, 14.449)
"""The 2.5 % and 97.5 % quantiles of a chi-square with 6 degrees of freedom."""


@dataclass(frozen=True)
class SequenceNees:
    """NEES of one sequence.

    Attributes:
        scene: scene name.
        seed: simulation seed.
        frames: frames tracked.
        registered: frames registered (status ok) with a covariance.
        missed: registered frames that missed the motion (see the module docstring).
        mean: mean NEES over the registered frames.
        mean_without_missed: mean NEES over the registered frames that did not miss.
        median: median NEES.
        within_95: fraction of frames inside the central 95 % of chi-square(6).
        mean_translation_error_m: mean ``||v||`` of the relative errors (m).
        mean_rotation_error_deg: mean ``||w||`` (deg).
        seconds: wall time of the tracking.
    """

    scene: str
    seed: int
    frames: int
    registered: int
    missed: int
    mean: float
    mean_without_missed: float
    median: float
    within_95: float
    mean_translation_error_m: float
    mean_rotation_error_deg: float
    seconds: float


def make_registrar(icp_double: bool, checkpoint: str | None) -> Any:
    """The registrar under test: the default Registrar, or the ICP double."""
    if icp_double:
        # The test doubles are test code, loaded from their files (they are not installed).
        tests = Path(__file__).resolve().parents[1] / 'test'
        for name in ('icp_double', 'prior_icp_double'):
            spec = importlib.util.spec_from_file_location(name, tests / f'{name}.py')
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = module
            spec.loader.exec_module(module)
        return sys.modules['prior_icp_double'].PriorIcpRegistrar()
    from ropnet_core.registration import Registrar, RegistrarConfig

    config = RegistrarConfig()
    if checkpoint:
        import dataclasses

        config = dataclasses.replace(
            config, network=dataclasses.replace(config.network, checkpoint=checkpoint)
        )
    return Registrar(config)


def missed_motion(error: np.ndarray, T_gt: np.ndarray) -> bool:
    """True for an error (6,) that misses the true step ``T_gt`` (see the module docstring)."""
    step_m = float(np.linalg.norm(T_gt[:3, 3]))
    translation_m = float(np.linalg.norm(error[:3]))
    return translation_m > max(0.5 * step_m, 0.02) or np.degrees(np.linalg.norm(error[3:])) > 2.0


def sequence_nees(
    registrar: Any,
    scene: str,
    seed: int,
    num_frames: int,
    covariance_scale: float,
    model: tuple[float, float] | None = None,
) -> SequenceNees:
    """Track one simulated sequence and score its relative covariances; ``model``:
    ``(residual_scale, floor_ratio)`` to score instead of the tracker's covariance."""
    scenario = make_scenario(scene, seed=seed, duration_s=num_frames / 10.0 + 1.0)
    tracker = FrameTracker(registrar, TrackerConfig(covariance_scale=covariance_scale))
    nees, translation, rotation, missed = [], [], [], []
    T_world_reference = None
    frames = 0
    start = time.perf_counter()
    for frame in simulate_frames(scenario, num_frames, seed=seed):
        try:
            result = tracker.process(frame.points, frame.stamp_ns)
        except InputError:
            continue
        frames += 1
        if result.status is TrackStatus.OK and result.relative_covariance is not None:
            T_gt = np.linalg.inv(T_world_reference) @ frame.T_world_sensor
            error = se3_log(np.linalg.inv(T_gt) @ result.T_prev_current)
            covariance = result.relative_covariance
            if model is not None and result.degenerate_directions == 0:
                covariance = relative_covariance(result.registration, covariance_scale, *model)
            nees.append(float(error @ np.linalg.solve(covariance, error)))
            missed.append(missed_motion(error, T_gt))
            translation.append(float(np.linalg.norm(error[:3])))
            rotation.append(float(np.degrees(np.linalg.norm(error[3:]))))
        if result.status in (TrackStatus.OK, TrackStatus.FIRST, TrackStatus.RESET) or (
            result.reinitialised
        ):
            T_world_reference = frame.T_world_sensor
    seconds = time.perf_counter() - start
    values = np.array(nees) if nees else np.full(1, np.nan)
    hits = values[~np.array(missed, bool)] if nees else values
    low, high = CHI2_6_95
    return SequenceNees(
        scene=scene,
        seed=seed,
        frames=frames,
        registered=len(nees),
        missed=int(sum(missed)),
        mean=float(np.mean(values)),
        mean_without_missed=float(np.mean(hits)) if len(hits) else float('nan'),
        median=float(np.median(values)),
        within_95=float(np.mean((values >= low) & (values <= high))),
        mean_translation_error_m=float(np.mean(translation)) if translation else float('nan'),
        mean_rotation_error_deg=float(np.mean(rotation)) if rotation else float('nan'),
        seconds=seconds,
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--scenes', default='turntable,street')
    parser.add_argument('--seeds', default='0,1', help='reported seeds, comma separated')
    parser.add_argument('--frames', type=int, default=20)
    parser.add_argument('--tune-seed', type=int, default=None)
    parser.add_argument('--covariance-scale', type=float, default=None)
    parser.add_argument('--icp-double', action='store_true')
    parser.add_argument('--checkpoint', default=None)
    parser.add_argument(
        '--residual-scale',
        type=float,
        default=None,
        help=f'score relative_covariance with this residual_scale (package: {RESIDUAL_SCALE})',
    )
    parser.add_argument(
        '--floor-ratio',
        type=float,
        default=None,
        help=f'score relative_covariance with this floor_ratio (package: {FLOOR_RATIO})',
    )
    parser.add_argument('--json', type=Path, default=None)
    return parser


def _print(row: SequenceNees, label: str = '') -> None:
    print(
        f'{label}{row.scene:9s} seed {row.seed:3d}: NEES mean {row.mean:8.2f}, without the '
        f'{row.missed} missed {row.mean_without_missed:6.2f}, median {row.median:6.2f}, '
        f'{row.within_95:4.0%} in the chi2(6) 95 % band, '
        f'{row.registered}/{row.frames} registered, errors '
        f'{row.mean_translation_error_m * 1e3:.1f} mm / {row.mean_rotation_error_deg:.3f} deg, '
        f'{row.seconds:.0f} s',
        flush=True,
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    scenes = [s for s in args.scenes.split(',') if s]
    seeds = [int(s) for s in args.seeds.split(',') if s]
    if args.tune_seed is not None and args.tune_seed in seeds:
        print('error: the tuning seed must not be a reported seed', file=sys.stderr)
        return 2
    registrar = make_registrar(args.icp_double, args.checkpoint)
    model = None
    if args.residual_scale is not None or args.floor_ratio is not None:
        model = (
            RESIDUAL_SCALE if args.residual_scale is None else args.residual_scale,
            FLOOR_RATIO if args.floor_ratio is None else args.floor_ratio,
        )
    default_scale = TrackerConfig().covariance_scale
    scale = default_scale if args.covariance_scale is None else args.covariance_scale
    tuning: list[SequenceNees] = []
    if args.tune_seed is not None:
        tuning = [
            sequence_nees(registrar, scene, args.tune_seed, args.frames, 1.0, model)
            for scene in scenes
        ]
        for row in tuning:
            _print(row, 'tuning   ')
        scale = float(np.mean([row.mean_without_missed for row in tuning])) / 6.0
        print(f'covariance_scale from seed {args.tune_seed}: {scale:.4g}', flush=True)
    rows = [
        sequence_nees(registrar, scene, seed, args.frames, scale, model)
        for scene in scenes
        for seed in seeds
    ]
    print(f'covariance_scale {scale:.4g} (TrackerConfig default {default_scale:.4g})')
    for row in rows:
        _print(row)
    if args.json is not None:
        args.json.write_text(
            json.dumps(
                {
                    'covariance_scale': scale,
                    'residual_scale_floor_ratio': model or (RESIDUAL_SCALE, FLOOR_RATIO),
                    'registrar': 'icp_double' if args.icp_double else 'Registrar',
                    'tuning': [asdict(r) for r in tuning],
                    'sequences': [asdict(r) for r in rows],
                },
                indent=2,
            )
        )
    return 0


if __name__ == '__main__':
    sys.exit(main())
