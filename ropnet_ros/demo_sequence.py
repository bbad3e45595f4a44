"""``ropnet-demo``'s sequence mode: a simulated scan sequence replayed through the node's
frame-to-frame tracking, a table row per frame and a summary against the ground truth."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from ropnet_core.errors import DatasetError
from ropnet_ros.params import build_registrar
from ropnet_ros.replay import ReplayedFrame, ReplaySummary, load_parameters, replay
from ropnet_ros.simulate import SimulationResult, write_simulation
from ropnet_ros.trajectory import Trajectory, associate, read_tum, relative_pose_error

__all__ = [
    'DEFAULT_FRAMES',
    'TABLE_HEADER',
    'FrameRow',
    'SequenceDemo',
    'format_sequence_summary',
    'fresh_output_dir',
    'sequence_demo',
]

DEFAULT_FRAMES = 20
SIMULATION_DIR = 'simulation'
REPLAY_DIR = 'replay'
MAX_FOLDER_SUFFIX = 10_000
TABLE_HEADER = (
    f'{"frame":>5}  {"time (s)":>8}  {"status":<9}  {"fitness":>7}  '
    f'{"RPE t (mm)":>10}  {"RPE R (deg)":>11}  {"latency (ms)":>12}'
)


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
