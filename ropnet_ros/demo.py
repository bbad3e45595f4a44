"""``ropnet-demo``: ROPNet end to end on built-in data with the packaged checkpoint.

Sequence mode (the default) simulates a short scan sequence (:mod:`ropnet_ros.simulate`, a
depth camera orbiting objects on a turntable by default), replays it through ``register_node``'s
frame-to-frame tracking with the ROPNet ``Registrar`` (:func:`ropnet_ros.replay.replay`) and
prints one row per frame (status, fitness, relative pose error against the ground truth,
latency), then the trajectory errors and the files written. Everything goes into a fresh
folder::

    ropnet_demo/            (ropnet_demo_2, _3, ... when it exists: nothing is overwritten)
      simulation/           bag/ (/points, /ground_truth), ground_truth.tum, simulation.json
      replay/               bag/ (the node's outputs), trajectory.tum, trajectory.png,
                            errors.png, errors.csv, summary.json, parameters.yaml

Pair mode (``--pair``) registers one sample pair of the procedural shape generator, made with
the paper's test-time protocol (:func:`ropnet_core.data.pairs.make_pair`), with the network alone
(no preprocessing, no ICP) and prints the recovered transform, the ground truth and the paper's
errors. It writes nothing.

Both use ``ropnet_core/weights/ropnet_default.pt`` unless ``--checkpoint`` names another; a
missing checkpoint is reported before anything is written (exit code 1).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from ropnet_core.checkpoint import default_checkpoint_path, validate_checkpoint_path
from ropnet_core.errors import CheckpointError, DatasetError, RopnetError
from ropnet_ros.params import build_registrar
from ropnet_ros.replay import ReplayedFrame, ReplaySummary, load_parameters, replay
from ropnet_ros.scenes import SCENARIOS
from ropnet_ros.simulate import SimulationResult, write_simulation
from ropnet_ros.trajectory import Trajectory, associate, read_tum, relative_pose_error

__all__ = [
    'DEFAULT_FAMILY',
    'DEFAULT_FRAMES',
    'DEFAULT_OUTPUT',
    'FrameRow',
    'PairDemo',
    'SequenceDemo',
    'fresh_output_dir',
    'main',
    'pair_demo',
    'resolve_checkpoint',
    'sequence_demo',
]

DEFAULT_OUTPUT = Path('ropnet_demo')
DEFAULT_FRAMES = 20
DEFAULT_FAMILY = 'airplane'
"""Shape family of the ``--pair`` sample (not symmetric, seen in training)."""
SIMULATION_DIR = 'simulation'
REPLAY_DIR = 'replay'
MAX_FOLDER_SUFFIX = 10_000
TABLE_HEADER = (
    f'{"frame":>5}  {"time (s)":>8}  {"status":<9}  {"fitness":>7}  '
    f'{"RPE t (mm)":>10}  {"RPE R (deg)":>11}  {"latency (ms)":>12}'
)


# ---------------------------------------------------------------------------------------------
# Checkpoint and output folder
# ---------------------------------------------------------------------------------------------


def resolve_checkpoint(path: str | Path | None) -> Path:
    """The checkpoint to use: ``path``, or the packaged default when None.

    Raises:
        CheckpointError: the file does not exist; for the default, the message says that no
            trained checkpoint is packaged yet and how to pass one.
    """
    if path is not None:
        return validate_checkpoint_path(path)
    default = default_checkpoint_path()
    if not default.is_file():
        raise CheckpointError(
            f'no trained checkpoint is packaged yet: {default} does not exist. Train one '
            '(ropnet-train, see the README) and export it there, or pass --checkpoint PATH '
            "(e.g. a training run's best.pt)"
        )
    return default


def fresh_output_dir(requested: str | Path) -> Path:
    """Create and return ``requested``, or ``<name>_2``, ``<name>_3``, ... when it exists.

    Nothing that exists is ever reused or overwritten; the folder is created here, so two demos
    started at once get different folders.

    Raises:
        DatasetError: the folder cannot be created (e.g. the parent is not writable).
    """
    requested = Path(requested)
    for suffix in range(1, MAX_FOLDER_SUFFIX + 1):
        candidate = requested if suffix == 1 else requested.with_name(f'{requested.name}_{suffix}')
        try:
            candidate.mkdir(parents=True)
        except FileExistsError:
            continue
        except OSError as err:
            raise DatasetError(f'cannot create the output folder {candidate}: {err}') from err
        return candidate
    raise DatasetError(
        f'{requested} and {MAX_FOLDER_SUFFIX - 1} numbered folders beside it '
        'exist; pass another --output'
    )


# ---------------------------------------------------------------------------------------------
# Sequence mode
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameRow:
    """One row of the per-frame table.

    Attributes:
        index: frame number from 0.
        time_s: stamp relative to the first frame (s).
        status: the tracker's status (``first``, ``ok``, ``invalid``, ``reset``) or why the
            frame was skipped (``malformed``, ``refused``).
        fitness: registration fitness in [0, 1]; None without a registration.
        rpe_translation_m: relative pose error to the previous frame against the ground
            truth, translation (m); None for the first frame or without ground truth.
        rpe_rotation_deg: the same, rotation (deg).
        latency_s: processing time of the frame (s).
    """

    index: int
    time_s: float
    status: str
    fitness: float | None
    rpe_translation_m: float | None
    rpe_rotation_deg: float | None
    latency_s: float

    def format(self) -> str:
        """The row aligned under :data:`TABLE_HEADER`."""

        def number(value: float | None, scale: float, digits: int, width: int) -> str:
            return f'{"-":>{width}}' if value is None else f'{value * scale:>{width}.{digits}f}'

        return (
            f'{self.index:>5}  {self.time_s:>8.3f}  {self.status:<9}  '
            f'{number(self.fitness, 1.0, 3, 7)}  '
            f'{number(self.rpe_translation_m, 1e3, 2, 10)}  '
            f'{number(self.rpe_rotation_deg, 1.0, 3, 11)}  '
            f'{number(self.latency_s, 1e3, 1, 12)}'
        )


class _FrameTable:
    """``on_frame`` callback of the replay: computes each frame's row and prints it at once."""

    def __init__(self, truth: Trajectory, stream: TextIO) -> None:
        self.truth = truth
        self.stream = stream
        self.rows: list[FrameRow] = []
        self._first_stamp_ns: int | None = None
        self._previous: tuple[int, np.ndarray] | None = None

    def __call__(self, frame: ReplayedFrame) -> None:
        if self._first_stamp_ns is None:
            self._first_stamp_ns = frame.stamp_ns
            print(TABLE_HEADER, file=self.stream, flush=True)
        result = frame.result
        fitness = rpe_t = rpe_r = None
        if result is not None:
            if result.registration is not None:
                fitness = float(result.registration.fitness)
            if self._previous is not None and frame.stamp_ns > self._previous[0]:
                rpe_t, rpe_r = self._relative_error(frame.stamp_ns, result.T_odom_current)
            self._previous = (frame.stamp_ns, result.T_odom_current)
        row = FrameRow(
            index=frame.index,
            time_s=(frame.stamp_ns - self._first_stamp_ns) * 1e-9,
            status=frame.status,
            fitness=fitness,
            rpe_translation_m=rpe_t,
            rpe_rotation_deg=rpe_r,
            latency_s=frame.latency_s,
        )
        self.rows.append(row)
        print(row.format(), file=self.stream, flush=True)

    def _relative_error(
        self, stamp_ns: int, pose: np.ndarray
    ) -> tuple[float | None, float | None]:
        """RPE of the motion since the previous tracked frame, as ``ropnet-replay`` measures it
        over the whole trajectory."""
        previous_stamp, previous_pose = self._previous
        estimate = Trajectory(
            np.array([previous_stamp, stamp_ns], dtype=np.int64), np.stack([previous_pose, pose])
        )
        index_estimate, index_truth = associate(estimate, self.truth)
        if len(index_estimate) < 2:
            return None, None
        rpe = relative_pose_error(estimate.subset(index_estimate), self.truth.subset(index_truth))
        return float(rpe.translation_errors_m[0]), float(rpe.rotation_errors_deg[0])


@dataclass(frozen=True)
class SequenceDemo:
    """What :func:`sequence_demo` did.

    Attributes:
        output: the folder holding everything (the requested one or a numbered sibling).
        simulation: the simulated input (bag, ground truth).
        summary: the replay's summary (counts, latency, ATE/RPE, files).
        rows: the per-frame table.
    """

    output: Path
    simulation: SimulationResult
    summary: ReplaySummary
    rows: list[FrameRow] = field(default_factory=list)


def sequence_demo(
    output: str | Path,
    checkpoint: str | Path,
    *,
    scene: str = 'turntable',
    num_frames: int = DEFAULT_FRAMES,
    seed: int = 0,
    device: str = 'cpu',
    stream: TextIO | None = None,
) -> SequenceDemo:
    """Simulate ``num_frames`` of ``scene`` into ``OUT/simulation`` and replay them through the
    node's tracking into ``OUT/replay``, printing the per-frame table to ``stream``.

    ``OUT`` is ``output``, or its first free numbered sibling when it exists
    (:func:`fresh_output_dir`); it is created only once the network has loaded.

    Args:
        output: the requested output folder.
        checkpoint: ROPNet checkpoint for the node's ``Registrar``.
        scene: one of :data:`ropnet_ros.scenes.SCENARIOS`.
        num_frames: frames to simulate (>= 1).
        seed: scene layout and sensor noise seed.
        device: torch device of the network (``cpu``, ``cuda``, ``cuda:N``).
        stream: where the table goes (default: standard output).

    Raises:
        CheckpointError: the checkpoint cannot be loaded.
        InputError: a bad argument (scene, frames, device).
        DatasetError: the outputs cannot be written.
    """
    requested = Path(output)
    stream = sys.stdout if stream is None else stream
    # The network is loaded (and the checkpoint checked) before any file is written.
    parameters = {'checkpoint': str(checkpoint), 'device': device}
    registrar = build_registrar(load_parameters(parameters))
    output = fresh_output_dir(requested)
    if output != requested:
        print(f'{requested} exists; writing to {output} instead', file=stream)
    print(
        f'simulating {num_frames} {scene} frames (seed {seed}) into {output}, replaying them '
        "through register_node's tracking",
        file=stream,
        flush=True,
    )
    simulation = write_simulation(
        output / SIMULATION_DIR, scene=scene, num_frames=num_frames, seed=seed
    )
    table = _FrameTable(read_tum(simulation.tum_path), stream)
    summary = replay(
        simulation.bag_path,
        output / REPLAY_DIR,
        registrar,
        parameters=parameters,
        ground_truth=simulation.tum_path,
        on_frame=table,
    )
    return SequenceDemo(output=output, simulation=simulation, summary=summary, rows=table.rows)


def _stat(truth: dict[str, Any], key: str, name: str) -> float | None:
    value = truth.get(key, {}).get(name)
    return None if value is None else float(value)


def format_sequence_summary(demo: SequenceDemo) -> str:
    """The summary printed after the table: counts, ATE, RPE, speed and the files written."""
    summary = demo.summary
    truth = summary.ground_truth or {}
    lines = [
        (
            f'{summary.frames} frames: {summary.registered} registered, {summary.invalid} '
            f'invalid, {summary.resets} resets, {summary.refused} refused'
        )
    ]
    ate = _stat(truth, 'ate_m', 'rmse')
    rpe_t = _stat(truth, 'rpe_translation_m', 'rmse')
    rpe_r = _stat(truth, 'rpe_rotation_deg', 'rmse')
    if ate is not None:
        lines.append(
            f'ATE rmse {ate * 1e3:.2f} mm (SE(3)-aligned, {truth["matched_frames"]} '
            f'frames); RPE rmse {rpe_t * 1e3:.2f} mm / {rpe_r:.3f} deg per frame'
        )
    else:
        lines.append(f'no trajectory error: {truth.get("note", "no ground truth matched")}')
    speed = summary.frames_per_s
    median = summary.latency_s.get('median')
    lines.append(f'speed {speed:.2f} frames/s' if speed is not None else 'speed: no frames')
    if median is not None:
        lines[-1] += (
            f', latency median {median * 1e3:.1f} ms, p95 {summary.latency_s["p95"] * 1e3:.1f} ms'
        )
    lines.append(f'written to {demo.output}/:')
    files = {'input bag': demo.simulation.bag_path, 'ground truth': demo.simulation.tum_path}
    files.update(
        {
            ('output bag' if name == 'bag' else name.replace('_', ' ')): Path(path)
            for name, path in summary.files.items()
        }
    )
    width = max(len(name) for name in files)
    lines.extend(f'  {name:<{width}}  {path}' for name, path in files.items())
    return '\n'.join(lines)


# ---------------------------------------------------------------------------------------------
# Pair mode
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PairDemo:
    """What :func:`pair_demo` did.

    Attributes:
        family: shape family of the sample.
        seed: seed of the shape and of the pair.
        num_source: source points (N, after the crop).
        num_target: target points (M).
        T_pred: (4, 4) float64 the network's ``T_target_source`` (unit-sphere units).
        T_gt: (4, 4) float64 the ground truth.
        error_r_deg: Error(R), the isotropic rotation error (deg).
        error_t: Error(t), the isotropic translation error (unit-sphere units).
        mae_r_deg: MAE(R) (deg).
        mae_t: MAE(t).
        seconds: duration of the forward pass (s).
        random_frame: whether the pair was put in a random world frame.
        overlap_auc: ROC AUC of the network's source overlap scores against the true overlap.
        figure: the PNG of the aligned pair coloured by overlap score, when one was written.
    """

    family: str
    seed: int
    num_source: int
    num_target: int
    T_pred: np.ndarray
    T_gt: np.ndarray
    error_r_deg: float
    error_t: float
    mae_r_deg: float
    mae_t: float
    seconds: float
    random_frame: bool = False
    overlap_auc: float = float('nan')
    figure: Path | None = None


def pair_demo(
    checkpoint: str | Path,
    *,
    family: str = DEFAULT_FAMILY,
    seed: int = 0,
    device: str = 'cpu',
    random_frame: bool = False,
    figure: str | Path | None = None,
) -> PairDemo:
    """Register one procedural sample pair (paper test-time protocol) with the network alone.

    Args:
        checkpoint: ROPNet checkpoint.
        family: procedural shape family (:func:`ropnet_core.data.procedural.family_names`).
        seed: seeds the shape and the pair (crop, transform, noise).
        device: torch device.
        random_frame: put the pair in a random world frame (the random-frame protocol).
        figure: write a PNG of the pair aligned by the network, the source coloured by its
            overlap score beside the true overlap (:func:`ropnet_core.plots.overlap_figure`).

    Raises:
        CheckpointError: the checkpoint cannot be loaded.
        InputError: unknown family or a bad device.
    """
    import torch

    from ropnet_core.checkpoint import load_model
    from ropnet_core.config import PairConfig
    from ropnet_core.data.pairs import make_pair
    from ropnet_core.data.procedural import generate_shape
    from ropnet_core.metrics import overlap_roc_auc, registration_errors
    from ropnet_core.plots import overlap_figure

    model = load_model(checkpoint, device=device)
    points, normals = generate_shape(family, seed)
    config = PairConfig(random_frame=random_frame)
    pair = make_pair(points, normals, config, np.random.default_rng([seed, 1]), train=False)
    target_device = next(model.parameters()).device
    src = torch.from_numpy(pair.src)[None].to(target_device)
    tgt = torch.from_numpy(pair.tgt)[None].to(target_device)
    start = time.perf_counter()
    with torch.inference_mode():
        out = model(src, tgt)
    seconds = time.perf_counter() - start
    T_pred = out.T_target_source[0].double().cpu()
    T_gt = torch.from_numpy(pair.T_gt).double()
    errors = registration_errors(T_pred[None], T_gt[None])
    scores = out.overlap_src[0].float().cpu().numpy()
    auc = overlap_roc_auc(scores[None], pair.overlap_src[None]).pooled
    if figure is not None:
        figure = overlap_figure(
            pair.src[:, :3],
            pair.tgt[:, :3],
            T_pred.numpy(),
            scores,
            truth=pair.overlap_src,
            path=figure,
            title=f'{family}, seed {seed}: Error(R) {float(errors.error_r_deg[0]):.2f} deg, '
            f'overlap AUC {auc:.2f}',
        )
    return PairDemo(
        family=family,
        seed=seed,
        num_source=len(pair.src),
        num_target=len(pair.tgt),
        T_pred=T_pred.numpy(),
        T_gt=T_gt.numpy(),
        error_r_deg=float(errors.error_r_deg[0]),
        error_t=float(errors.error_t[0]),
        mae_r_deg=float(errors.mae_r_deg[0]),
        mae_t=float(errors.mae_t[0]),
        seconds=seconds,
        random_frame=random_frame,
        overlap_auc=float(auc),
        figure=None if figure is None else Path(figure),
    )


def _matrix_lines(T: np.ndarray) -> list[str]:
    return ['  [' + ' '.join(f'{value:+.4f}' for value in row) + ']' for row in T]


def _euler_xyz_deg(T: np.ndarray) -> str:
    from scipy.spatial.transform import Rotation

    angles = Rotation.from_matrix(T[:3, :3]).as_euler('xyz', degrees=True)
    return ', '.join(f'{a:+.2f}' for a in angles)


def format_pair(demo: PairDemo) -> str:
    """The transforms and the errors of a :class:`PairDemo`, as printed."""
    header = (
        f'sample pair: procedural {demo.family!r}, seed {demo.seed}, {demo.num_source} '
        f'source and {demo.num_target} target points (unit sphere, paper test protocol '
        f'with noise{", in a random world frame" if demo.random_frame else ""})'
    )
    lines = [
        header,
        'recovered T_target_source (network only):',
        *_matrix_lines(demo.T_pred),
        'ground truth T_target_source:',
        *_matrix_lines(demo.T_gt),
    ]
    for name, T in (('recovered', demo.T_pred), ('ground truth', demo.T_gt)):
        lines.append(
            f'{name:>12}: euler xyz ({_euler_xyz_deg(T)}) deg, translation '
            f'({", ".join(f"{v:+.4f}" for v in T[:3, 3])})'
        )
    lines.append(
        f'Error(R) {demo.error_r_deg:.3f} deg, Error(t) {demo.error_t:.5f}, '
        f'MAE(R) {demo.mae_r_deg:.3f} deg, MAE(t) {demo.mae_t:.5f} '
        f'({demo.seconds * 1e3:.0f} ms)'
    )
    lines.append(f'overlap score ROC AUC {demo.overlap_auc:.3f} (0.5 = chance)')
    if demo.figure is not None:
        lines.append(f'figure: {demo.figure}')
    return '\n'.join(lines)


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def _frames(text: str) -> int:
    value = int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f'needs at least 2 frames, got {value}')
    return value


def _parser() -> argparse.ArgumentParser:
    from ropnet_core.data.procedural import family_names

    parser = argparse.ArgumentParser(
        prog='ropnet-demo',
        description="Simulate a short scan sequence, replay it through register_node's "
        'tracking with the packaged ROPNet checkpoint and print per-frame and '
        'summary errors against the ground truth (outputs in a fresh folder); '
        'or, with --pair, register one built-in sample pair with the network.',
    )
    parser.add_argument(
        '--pair',
        action='store_true',
        help='register one procedural sample pair with the network alone and '
        'print the transform and its errors (writes nothing unless --figure)',
    )
    parser.add_argument(
        '--random-frame',
        action='store_true',
        help='with --pair: put the pair in a random world frame',
    )
    parser.add_argument(
        '--figure',
        type=Path,
        default=None,
        help='with --pair: write a PNG of the aligned pair coloured by overlap score',
    )
    parser.add_argument(
        '--checkpoint',
        type=Path,
        default=None,
        help=f'ROPNet checkpoint (default: the packaged '
        f'ropnet_core/weights/{default_checkpoint_path().name})',
    )
    parser.add_argument(
        '--output',
        type=Path,
        default=DEFAULT_OUTPUT,
        help='output folder; when it exists, the first free OUTPUT_2, '
        'OUTPUT_3, ... is used (default: ./ropnet_demo)',
    )
    parser.add_argument(
        '--frames',
        type=_frames,
        default=DEFAULT_FRAMES,
        help=f'frames of the sequence (default {DEFAULT_FRAMES})',
    )
    parser.add_argument(
        '--scene',
        choices=SCENARIOS,
        default='turntable',
        help='turntable (depth camera, objects) or street (LiDAR); default turntable',
    )
    parser.add_argument(
        '--seed',
        type=int,
        default=0,
        help='seed of the scene and noise (or of the shape and pair)',
    )
    parser.add_argument(
        '--family',
        choices=family_names(),
        default=DEFAULT_FAMILY,
        help=f'shape family of the --pair sample (default {DEFAULT_FAMILY})',
    )
    parser.add_argument(
        '--device',
        default='cpu',
        help="torch device of the network: 'cpu', 'cuda' or 'cuda:N' (default cpu)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ropnet-demo``.

    Returns:
        0 on success, 1 on an error (message on stderr, e.g. no checkpoint), 130 on Ctrl-C.
    """
    from ropnet_core.device import resolve_device

    args = _parser().parse_args(argv)
    try:
        device = str(resolve_device(args.device))
        checkpoint = resolve_checkpoint(args.checkpoint)
        print(f'checkpoint: {checkpoint}', flush=True)
        if args.pair:
            print(
                format_pair(
                    pair_demo(
                        checkpoint,
                        family=args.family,
                        seed=args.seed,
                        device=device,
                        random_frame=args.random_frame,
                        figure=args.figure,
                    )
                )
            )
            return 0
        demo = sequence_demo(
            args.output,
            checkpoint,
            scene=args.scene,
            num_frames=args.frames,
            seed=args.seed,
            device=device,
        )
    except RopnetError as err:
        print(f'ropnet-demo: error: {err}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    print(format_sequence_summary(demo))
    return 130 if demo.summary.interrupted or demo.simulation.interrupted else 0


if __name__ == '__main__':
    sys.exit(main())
