"""``ropnet-simulate``: a simulated range sensor moving through a scene, written as a rosbag2.

The output folder holds::

    bag/                   rosbag2 (sqlite3 or mcap): /points (sensor_msgs/PointCloud2, frame
                           ``sensor``, x y z float32 in the sensor frame; with a rolling
                           shutter also ``t`` uint32, ns after the stamp, as an Ouster
                           driver writes it) and /ground_truth
                           (nav_msgs/Odometry: the sensor's pose in ``world``, body twist from
                           consecutive poses)
    ground_truth.tum       the same poses, ``timestamp tx ty tz qx qy qz qw``
    simulation.json        scene, seed, rate, sensor and frame count

The scenes, sensors and ray caster live in :mod:`ropnet_ros.scenes` (ROS-free); bags are written
with ``rosbags``, so no ROS installation is needed. Example::

    ropnet-simulate --scene street --frames 100 --output runs/street
    ropnet-replay runs/street/bag --output runs/street_replay

With ``--rolling-shutter`` the street's LiDAR sweeps over the frame period (each point measured
from the pose of its instant, :func:`ropnet_ros.scenes.scan_sweep`); the stamp and the ground
truth are the sweep's start, the instant deskewing corrects to.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ropnet_core.errors import DatasetError, InputError, RopnetError
from ropnet_ros.scenes import SCENARIOS, Scenario, make_scenario, scan, scan_sweep
from ropnet_ros.simulate_messages import (
    GROUND_TRUTH_TOPIC,
    POINTS_TOPIC,
    SENSOR_FRAME,
    WORLD_FRAME,
    _frame_messages,
)
from ropnet_ros.trajectory import Trajectory, write_tum

if TYPE_CHECKING:
    from ropnet_ros.messages import MessageTypes

__all__ = [
    'GROUND_TRUTH_TOPIC',
    'OUTPUT_NAMES',
    'POINTS_TOPIC',
    'SENSOR_FRAME',
    'START_STAMP_NS',
    'WORLD_FRAME',
    'SimulatedFrame',
    'SimulationResult',
    'frame_stamps_ns',
    'main',
    'prepare_output_dir',
    'simulate_frames',
    'storage_plugin',
    'write_simulation',
]

START_STAMP_NS = 1_700_000_000_000_000_000
"""Stamp of the first frame (ns since the epoch): fixed, so that outputs are reproducible."""
BAG_NAME = 'bag'
TUM_NAME = 'ground_truth.tum'
INFO_NAME = 'simulation.json'
OUTPUT_NAMES = (BAG_NAME, TUM_NAME, INFO_NAME)
"""What :func:`write_simulation` creates inside the output folder."""
STORAGES = ('sqlite3', 'mcap')


@dataclass(frozen=True)
class SimulatedFrame:
    """One scan.

    Attributes:
        index: frame number from 0.
        stamp_ns: acquisition time (ns since the epoch).
        points: (N,3) float32 points in the sensor frame (m) (of each point's instant with a
            rolling shutter).
        T_world_sensor: (4,4) float64 ground-truth pose of the sensor at the stamp.
        times_s: (N,) float64 time of each point after the stamp (s); None for a global
            shutter.
    """

    index: int
    stamp_ns: int
    points: np.ndarray
    T_world_sensor: np.ndarray
    times_s: np.ndarray | None = None


@dataclass(frozen=True)
class SimulationResult:
    """What :func:`write_simulation` wrote.

    Attributes:
        bag_path: the rosbag2 folder.
        tum_path: the ground-truth TUM file.
        info_path: the JSON description.
        num_frames: frames written (fewer than asked when interrupted).
        num_points: points over all frames.
        interrupted: the run was stopped early (Ctrl-C); what was written is complete.
    """

    bag_path: Path
    tum_path: Path
    info_path: Path
    num_frames: int
    num_points: int
    interrupted: bool = False


def frame_stamps_ns(num_frames: int, rate_hz: float, start_ns: int = START_STAMP_NS) -> np.ndarray:
    """(num_frames,) int64 stamps (ns) at ``rate_hz``, rounded to the nanosecond."""
    if rate_hz <= 0 or not np.isfinite(rate_hz):
        raise InputError(f'rate_hz must be a positive number, got {rate_hz}')
    return start_ns + np.rint(np.arange(num_frames) * (1e9 / rate_hz)).astype(np.int64)


def simulate_frames(
    scenario: Scenario,
    num_frames: int,
    rate_hz: float = 10.0,
    seed: int = 0,
    noise: bool = True,
    start_ns: int = START_STAMP_NS,
) -> Iterator[SimulatedFrame]:
    """Scan ``scenario`` at ``rate_hz``.

    Frame ``k`` draws its noise from its own generator (seeded by ``seed`` and ``k``), so any
    frame can be reproduced alone.

    Args:
        scenario: scene, sensor and trajectory.
        num_frames: frames to simulate (>= 1).
        rate_hz: frame rate (Hz).
        seed: noise seed.
        noise: add the sensor's range noise and dropout.
        start_ns: stamp of frame 0 (ns).

    Yields:
        :class:`SimulatedFrame` in time order.
    """
    if num_frames < 1:
        raise InputError(f'num_frames must be >= 1, got {num_frames}')
    stamps = frame_stamps_ns(num_frames, rate_hz, start_ns)
    for index, stamp_ns in enumerate(stamps):
        time_s = (int(stamp_ns) - start_ns) * 1e-9
        pose = scenario.pose_at(time_s)
        rng = np.random.default_rng([seed, 3, index])
        times_s = None
        if scenario.rolling_shutter:
            points, times_s = scan_sweep(
                scenario.scene,
                scenario.sensor,
                scenario.pose_at,
                time_s,
                1.0 / rate_hz,
                rng,
                noise=noise,
            )
        else:
            points = scan(scenario.scene, scenario.sensor, pose, rng, noise=noise)
        yield SimulatedFrame(
            index=index,
            stamp_ns=int(stamp_ns),
            points=points,
            T_world_sensor=pose,
            times_s=times_s,
        )


def prepare_output_dir(output: Path, names: Sequence[str], overwrite: bool) -> None:
    """Make ``output`` ready for a run that writes ``names`` inside it.

    An existing ``output`` is refused unless ``overwrite``; then only ``names`` are removed, so a
    mistyped path never loses anything else.

    Raises:
        DatasetError: ``output`` exists (without ``overwrite``) or is not a folder.
    """
    if output.exists() or output.is_symlink():
        if not overwrite:
            raise DatasetError(f'output {output} exists; pass --overwrite to replace it')
        if not output.is_dir():
            raise DatasetError(f'output {output} exists and is not a folder')
        for name in names:
            path = output / name
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            elif path.exists() or path.is_symlink():
                path.unlink()
    output.mkdir(parents=True, exist_ok=True)


def storage_plugin(storage: str) -> Any:
    """The ``rosbags`` storage plugin named ``storage`` (``sqlite3`` or ``mcap``)."""
    from rosbags.rosbag2 import StoragePlugin

    if storage not in STORAGES:
        raise InputError(f'storage must be one of {list(STORAGES)}, got {storage!r}')
    return StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3


def write_simulation(
    output: str | Path,
    scene: str = 'turntable',
    num_frames: int = 100,
    seed: int = 0,
    rate_hz: float = 10.0,
    storage: str = 'sqlite3',
    overwrite: bool = False,
    progress: bool = False,
    scenario: Scenario | None = None,
    rolling_shutter: bool = False,
    speed_m_s: float | None = None,
    sway_deg: float = 0.0,
) -> SimulationResult:
    """Simulate a sequence and write the bag, the TUM ground truth and a JSON description.

    Args:
        output: folder to create (see the module docstring for its content).
        scene: one of :data:`ropnet_ros.scenes.SCENARIOS`; ignored when ``scenario`` is given.
        num_frames: frames (>= 1).
        seed: seeds the scene layout and the noise.
        rate_hz: frame rate (Hz).
        storage: ``sqlite3`` or ``mcap``.
        overwrite: replace the outputs of an earlier run in ``output``.
        progress: show a tqdm progress bar on stderr.
        scenario: a custom scenario (e.g. a low-resolution sensor in tests).
        rolling_shutter: the street's LiDAR sweeps over the frame period, points with a ``t``
            field (ignored when ``scenario`` is given: its own setting holds).
        speed_m_s: the street's forward speed (m/s); None: its default.
        sway_deg: the street's sensor yaw sway (deg, period 4 s).

    Returns:
        :class:`SimulationResult`. A Ctrl-C stops early with ``interrupted`` set; the bag and the
        TUM file then hold the frames done and are complete.

    Raises:
        InputError: bad arguments.
        DatasetError: ``output`` exists (without ``overwrite``) or cannot be written. A write
            that fails part way (a full disk) still closes the bag, which then holds what was
            written, and the TUM file holds the complete frames; ``simulation.json`` is not
            written.
    """
    plugin = _checked_storage(num_frames, rate_hz, storage)
    scenario = scenario or make_scenario(
        scene,
        seed,
        duration_s=(num_frames - 1) / rate_hz,
        rolling_shutter=rolling_shutter,
        speed_m_s=speed_m_s,
        sway_deg=sway_deg,
    )
    output = Path(output)
    prepare_output_dir(output, OUTPUT_NAMES, overwrite)
    bag_path, tum_path, info_path = (output / name for name in OUTPUT_NAMES)
    record = _write_bag(bag_path, plugin, scenario, num_frames, rate_hz, seed, progress)
    _write_ground_truth(tum_path, bag_path, record)
    info = _simulation_info(scenario, seed, rate_hz, num_frames, storage, record)
    info_path.write_text(json.dumps(info, indent=2) + '\n', encoding='utf-8')
    return record.result(bag_path, tum_path, info_path)


def _checked_storage(num_frames: int, rate_hz: float, storage: str) -> Any:
    """Validate the run's arguments before anything is written; the storage plugin.

    Raises:
        InputError: ``num_frames < 1``, an unknown ``storage`` or a rate that is not > 0.
    """
    if num_frames < 1:
        raise InputError(f'num_frames must be >= 1, got {num_frames}')
    plugin = storage_plugin(storage)
    frame_stamps_ns(1, rate_hz)  # validates the rate
    return plugin


@dataclass
class _BagRecord:
    """The frames a bag holds completely (both messages written) and how the writing ended.

    Attributes:
        stamps_ns: stamp (ns) of each complete frame.
        poses: (4, 4) float64 ground-truth pose of each complete frame.
        num_points: points over the complete frames.
        interrupted: a Ctrl-C stopped the writing.
        failure: the write error that stopped it (a full disk); None otherwise.
    """

    stamps_ns: list[int] = dataclasses.field(default_factory=list)
    poses: list[np.ndarray] = dataclasses.field(default_factory=list)
    num_points: int = 0
    interrupted: bool = False
    failure: Exception | None = None

    def add(self, frame: SimulatedFrame) -> None:
        """Count ``frame`` as complete."""
        self.stamps_ns.append(frame.stamp_ns)
        self.poses.append(frame.T_world_sensor)
        self.num_points += len(frame.points)

    def trajectory(self) -> Trajectory:
        """The ground truth of the complete frames, (F,) stamps and (F, 4, 4) poses."""
        return Trajectory(
            np.asarray(self.stamps_ns, dtype=np.int64), np.asarray(self.poses).reshape(-1, 4, 4)
        )

    def result(self, bag_path: Path, tum_path: Path, info_path: Path) -> SimulationResult:
        """The :class:`SimulationResult` of a run that wrote these frames to these paths."""
        return SimulationResult(
            bag_path=bag_path,
            tum_path=tum_path,
            info_path=info_path,
            num_frames=len(self.stamps_ns),
            num_points=self.num_points,
            interrupted=self.interrupted,
        )


def _write_bag(
    bag_path: Path,
    plugin: Any,
    scenario: Scenario,
    num_frames: int,
    rate_hz: float,
    seed: int,
    progress: bool,
) -> _BagRecord:
    """Simulate the frames into a rosbag2: /points (PointCloud2) and /ground_truth (Odometry).

    A Ctrl-C or a failed write (a full disk) stops the frames but leaves the Writer's with-block
    normally, so that the bag is closed with its metadata and holds the messages written; the
    record says which frames are complete and why it stopped.

    Raises:
        DatasetError: the bag cannot be opened, given its topics or closed.
    """
    from rosbags.rosbag2 import Writer, WriterError
    from rosbags.typesys import Stores, get_typestore
    from tqdm import tqdm

    from ropnet_ros.messages import rosbags_message_types

    typestore = get_typestore(Stores.ROS2_JAZZY)
    types = rosbags_message_types(typestore)
    record = _BagRecord()
    frames = simulate_frames(scenario, num_frames, rate_hz, seed)
    try:
        with Writer(bag_path, version=9, storage_plugin=plugin) as writer:
            connections = (
                writer.add_connection(
                    POINTS_TOPIC, types.PointCloud2.__msgtype__, typestore=typestore
                ),
                writer.add_connection(
                    GROUND_TRUTH_TOPIC, types.Odometry.__msgtype__, typestore=typestore
                ),
            )
            bar = tqdm(
                total=num_frames,
                unit='frame',
                desc=f'simulate {scenario.name}',
                disable=not progress,
                dynamic_ncols=True,
            )
            try:
                _write_frames(writer, connections, frames, typestore, types, record, bar)
            except KeyboardInterrupt:
                # Leave the with-block normally so that the bag is closed with its metadata.
                record.interrupted = True
            except (WriterError, OSError) as err:
                # A full disk: the same, or the Writer would abort the whole bag.
                record.failure = err
            finally:
                bar.close()
    except (WriterError, OSError) as err:
        raise DatasetError(f'cannot write the bag {bag_path}: {err}') from err
    return record


def _write_frames(
    writer: Any,
    connections: tuple[Any, Any],
    frames: Iterator[SimulatedFrame],
    typestore: Any,
    types: MessageTypes,
    record: _BagRecord,
    bar: Any,
) -> None:
    """Write each frame's cloud, then its ground truth, to the (points, ground truth)
    ``connections``; a frame joins ``record`` once both are written. Errors propagate."""
    points_conn, truth_conn = connections
    for frame in frames:
        previous = (record.stamps_ns[-1], record.poses[-1]) if record.poses else None
        cloud_msg, truth_msg = _frame_messages(frame, previous, types)
        writer.write(
            points_conn,
            frame.stamp_ns,
            typestore.serialize_cdr(cloud_msg, types.PointCloud2.__msgtype__),
        )
        writer.write(
            truth_conn,
            frame.stamp_ns,
            typestore.serialize_cdr(truth_msg, types.Odometry.__msgtype__),
        )
        record.add(frame)
        bar.update()


def _write_ground_truth(tum_path: Path, bag_path: Path, record: _BagRecord) -> None:
    """The TUM file of the complete frames.

    Raises:
        DatasetError: the bag write failed (:func:`_write_partial_truth`).
    """
    if record.failure is not None:
        _write_partial_truth(tum_path, record.stamps_ns, record.poses, bag_path, record.failure)
    write_tum(tum_path, record.trajectory())


def _simulation_info(
    scenario: Scenario,
    seed: int,
    rate_hz: float,
    num_frames: int,
    storage: str,
    record: _BagRecord,
) -> dict[str, Any]:
    """The content of ``simulation.json``: scene, seed, rate, sensor, frames and topics."""
    return {
        'scene': scenario.name,
        'description': scenario.description,
        'seed': seed,
        'rate_hz': rate_hz,
        'frames': len(record.stamps_ns),
        'frames_requested': num_frames,
        'interrupted': record.interrupted,
        'points': record.num_points,
        'storage': storage,
        'topics': {'points': POINTS_TOPIC, 'ground_truth': GROUND_TRUTH_TOPIC},
        'frame_ids': {'sensor': SENSOR_FRAME, 'world': WORLD_FRAME},
        'sensor': {'type': type(scenario.sensor).__name__, **dataclasses.asdict(scenario.sensor)},
        'primitives': len(scenario.scene),
        'rolling_shutter': scenario.rolling_shutter,
    }


def _write_partial_truth(
    tum_path: Path, stamps: list[int], poses: list[np.ndarray], bag_path: Path, failure: Exception
) -> None:
    """After a failed bag write: the ground truth of the complete frames, then the error.

    Raises:
        DatasetError: always, naming the bag, the error and the frames kept.
    """
    message = (
        f'cannot write the bag {bag_path}: {failure}; it holds the {len(stamps)} '
        f'complete frames written before'
    )
    try:
        write_tum(
            tum_path,
            Trajectory(np.asarray(stamps, dtype=np.int64), np.asarray(poses).reshape(-1, 4, 4)),
        )
    except OSError as err:
        raise DatasetError(
            f'{message}; the ground truth {tum_path} cannot be written either: {err}'
        ) from failure
    raise DatasetError(f'{message} (ground truth in {tum_path})') from failure


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='ropnet-simulate',
        description='Simulate a depth camera (turntable, object scale) or a LiDAR (street, '
        'metres) and write a rosbag2 of sensor_msgs/PointCloud2 frames with the '
        'ground truth (nav_msgs/Odometry topic and a TUM file).',
    )
    parser.add_argument('--scene', choices=SCENARIOS, required=True, help='scenario')
    parser.add_argument('--frames', type=int, required=True, help='number of frames')
    parser.add_argument(
        '--output',
        type=Path,
        required=True,
        help='output folder (bag/, ground_truth.tum, simulation.json)',
    )
    parser.add_argument('--seed', type=int, default=0, help='layout and noise seed')
    parser.add_argument('--rate-hz', type=float, default=10.0, help='frame rate (Hz)')
    parser.add_argument(
        '--storage', choices=STORAGES, default='sqlite3', help='rosbag2 storage plugin'
    )
    parser.add_argument(
        '--overwrite',
        action='store_true',
        help='replace the outputs of an earlier run in --output',
    )
    parser.add_argument(
        '--rolling-shutter',
        action='store_true',
        help='street: the LiDAR sweeps over the frame period; points get a t field (ns)',
    )
    parser.add_argument('--speed', type=float, help='street: forward speed (m/s; default 3)')
    parser.add_argument(
        '--sway-deg',
        type=float,
        default=0.0,
        help='street: yaw sway of the sensor (deg, period 4 s): a changing angular velocity',
    )
    parser.add_argument('--no-progress', action='store_true', help='hide the progress bar')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ropnet-simulate``; returns the exit code (0 ok, 1 error, 130 Ctrl-C)."""
    args = _parser().parse_args(argv)
    try:
        result = write_simulation(
            args.output,
            scene=args.scene,
            num_frames=args.frames,
            seed=args.seed,
            rate_hz=args.rate_hz,
            storage=args.storage,
            overwrite=args.overwrite,
            progress=not args.no_progress,
            rolling_shutter=args.rolling_shutter,
            speed_m_s=args.speed,
            sway_deg=args.sway_deg,
        )
    except RopnetError as err:
        print(f'ropnet-simulate: error: {err}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    print(
        f'{result.num_frames} frames, {result.num_points} points -> {result.bag_path} '
        f'(ground truth {result.tum_path})'
    )
    return 130 if result.interrupted else 0


if __name__ == '__main__':
    sys.exit(main())
