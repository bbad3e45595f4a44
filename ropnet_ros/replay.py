"""``ropnet-replay`` (also ``bag_replay``): run ``register_node``'s tracking offline on a bag.

Reads a rosbag2 (a folder, or a ``.db3``/``.mcap`` file) or a ROS 1 ``.bag`` with ``rosbags``
(no ROS needed), feeds
every ``sensor_msgs/PointCloud2`` frame of one topic through the node's
:class:`ropnet_ros.odometry.FrameTracker` with the node's parameters (offline, no frame is ever
dropped) and writes under ``--output DIR``::

    bag/              rosbag2 (the input's storage unless --storage; sqlite3 for a ROS 1
                      input) with the node's outputs,
                      stamped like the input: /register_node/relative_transform,
                      /register_node/odometry, /tf (tf2_msgs/TFMessage) and
                      /register_node/overlap_cloud
    trajectory.tum    the odometry pose of every frame (of ``base_frame``, or of the cloud's
                      frame without one), ``timestamp tx ty tz qx qy qz qw``
    summary.json      frames, invalid, resets, latency (median, p95), accuracy
    parameters.yaml   the parameters used, in the node's format
    trajectory.png    estimated (aligned) vs true trajectory
    errors.png/.csv   per-frame ATE and per-pair RPE (with ground truth only)

Ground truth comes from ``--ground-truth FILE.tum`` or from the input bag: a
``nav_msgs/Odometry`` topic (picked automatically when it is named like ``ground_truth`` or is the
only one) or, with ``--ground-truth-topic``, a ``tf2_msgs/TFMessage`` topic. The metrics are
:mod:`ropnet_ros.trajectory`'s ATE (SE(3)-aligned) and RPE (consecutive frames). The ground
truth is of the sensor (the cloud's frame); with a ``base_frame`` and ``frames.sensor_to_base``
(or ``--sensor-to-base``) both trajectories are the base's: ``T_world_base = T_world_sensor @
X^-1``.

Deskewing (``deskew.*``) works as in the node: clouds with a per-point time field are corrected
to their stamp at the mean velocity of the last two motions; ``--no-deskew`` turns it off.

Errors (missing input, no or ambiguous PointCloud2 topic, existing output, bad parameters) give a
clear message and exit code 1 before anything is written; a bag that turns out to be corrupt
half-way is reported the same way after the frames read so far were written out completely.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import yaml

from ropnet_core.errors import DatasetError, InputError, RopnetError
from ropnet_ros.messages import rosbags_message_types
from ropnet_ros.odometry import FrameTracker, RegistrarLike, parse_extrinsic
from ropnet_ros.params import NodeSettings, nested_defaults, tracker_config
from ropnet_ros.params import build_registrar as default_registrar
from ropnet_ros.replay_bag import (
    NODE_NAME,
    choose_topic,
    first_frame_id,
    ground_truth_from_bag,
    input_storage,
    open_reader,
)
from ropnet_ros.replay_cli import build_parser, summary_line
from ropnet_ros.replay_frames import FrameLoop, ReplayedFrame, run_frames, time_field_of
from ropnet_ros.replay_summary import (
    BAG_NAME,
    OUTPUT_NAMES,
    ReplaySummary,
    to_base,
    write_outputs,
)
from ropnet_ros.simulate import prepare_output_dir, storage_plugin
from ropnet_ros.trajectory import Trajectory, read_tum

__all__ = [
    'NODE_NAME',
    'OUTPUT_NAMES',
    'ReplaySummary',
    'ReplayedFrame',
    'load_parameters',
    'main',
    'replay',
    'time_field_of',
]

DEFAULT_BASE_FRAME = 'base_link'
"""``base_frame`` of a replay given ``--sensor-to-base`` without one."""


# ---------------------------------------------------------------------------------------------
# Parameters and the registrar
# ---------------------------------------------------------------------------------------------


def _flatten(values: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in values.items():
        name = f'{prefix}{key}'
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f'{name}.'))
        else:
            flat[name] = value
    return flat


def load_parameters(source: str | Path | Mapping[str, Any] | None) -> NodeSettings:
    """The node's settings from a parameter YAML file or a mapping.

    Args:
        source: a ROS 2 parameter file (``register_node: {ros__parameters: {...}}``; the node key
            may also be ``/register_node`` or ``/**``), a mapping of the same shape, a mapping of
            (nested or dotted) parameters, or None for the defaults.

    Raises:
        DatasetError: the file cannot be read or is not YAML.
        InputError: no ``ros__parameters`` for the node, or a parameter is unknown or invalid
            (:class:`ropnet_ros.errors.ParameterError`).
    """
    if source is None:
        return NodeSettings.from_values({})
    if isinstance(source, Mapping):
        document: Any = source
        origin = 'parameters'
    else:
        path = Path(source)
        try:
            document = yaml.safe_load(path.read_text(encoding='utf-8'))
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
            raise DatasetError(f'cannot read the parameter file {path}: {err}') from err
        origin = str(path)
    if document is None:
        document = {}
    if not isinstance(document, Mapping):
        raise InputError(f'{origin}: expected a mapping of parameters')
    sections = {
        key: value
        for key, value in document.items()
        if isinstance(value, Mapping) and 'ros__parameters' in value
    }
    if sections:
        for key in (NODE_NAME, f'/{NODE_NAME}', '/**'):
            if key in sections:
                values = sections[key]['ros__parameters']
                break
        else:
            raise InputError(
                f'{origin}: no ros__parameters for {NODE_NAME}; found sections {sorted(sections)}'
            )
    else:
        values = document
    if not isinstance(values, Mapping):
        raise InputError(f'{origin}: ros__parameters must be a mapping')
    return NodeSettings.from_values(_flatten(values))


def _parameters_yaml(settings: NodeSettings) -> str:
    nested = nested_defaults()
    for name, value in settings.values.items():
        *groups, leaf = name.split('.')
        node = nested
        for group in groups:
            node = node[group]
        node[leaf] = value
    return yaml.safe_dump({NODE_NAME: {'ros__parameters': nested}}, sort_keys=False)


def _with_extrinsic(settings: NodeSettings, sensor_to_base: str | None) -> NodeSettings:
    """``settings`` with ``--sensor-to-base`` in ``frames.sensor_to_base`` (and a base frame)."""
    if sensor_to_base is None:
        return settings
    values = dict(settings.values)
    values['frames.sensor_to_base'] = sensor_to_base
    values['base_frame'] = values['base_frame'] or DEFAULT_BASE_FRAME
    return NodeSettings.from_values(values)


@dataclass(frozen=True)
class _CloudSource:
    """The cloud topic of the input bag and what goes with it.

    Attributes:
        topic: the PointCloud2 topic replayed.
        connections: its connections in the reader.
        frame_id: ``header.frame_id`` of its first readable cloud ('' when none is).
        truth: the ground truth of the sensor, or None.
        truth_source: where ``truth`` came from ('' without one).
        T_base_sensor: (4, 4) mounting of the cloud's frame on ``base_frame``; None without a
            base frame (or when it is the cloud's).
    """

    topic: str
    connections: list[Any]
    frame_id: str
    truth: Trajectory | None
    truth_source: str
    T_base_sensor: np.ndarray | None


class _Codec(NamedTuple):
    """How the replay reads and writes messages.

    Attributes:
        typestore: the rosbags typestore of the output bag.
        decode: the input bag's decoder, ``(data, msgtype) -> message``.
    """

    typestore: Any
    decode: Callable[[bytes, str], Any]


def _replay_settings(
    parameters: str | Path | Mapping[str, Any] | None,
    sensor_to_base: str | None,
    deskew: bool | None,
    storage: str | None,
) -> NodeSettings:
    """The node's settings with the replay's ``sensor_to_base`` and ``deskew`` on top.

    Raises:
        InputError: bad parameters, or ``storage`` is neither None nor a known storage.
    """
    settings = _with_extrinsic(load_parameters(parameters), sensor_to_base)
    if deskew is not None:
        settings = NodeSettings.from_values({**settings.values, 'deskew.enabled': bool(deskew)})
    if storage is not None:
        storage_plugin(storage)
    return settings


@contextmanager
def _opened_bag(input_path: Path) -> Iterator[tuple[Any, _Codec]]:
    """The open reader of the input bag and the replay's codec; the reader is closed after."""
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    reader, decode = open_reader(input_path, typestore)
    try:
        yield reader, _Codec(typestore, decode)
    finally:
        reader.close()


def _ground_truth_file(
    ground_truth: str | Path | None, ground_truth_topic: str | None
) -> tuple[Trajectory | None, str]:
    """The ground truth of a TUM file and where it came from; (None, '') without a file."""
    if ground_truth is not None and ground_truth_topic is not None:
        raise InputError('give the ground truth as a file or as a topic, not both')
    truth = read_tum(ground_truth) if ground_truth is not None else None
    return truth, f'file {ground_truth}' if ground_truth is not None else ''


def _cloud_source(
    reader: Any,
    codec: _Codec,
    topic: str | None,
    settings: NodeSettings,
    truth_file: tuple[Trajectory | None, str],
    ground_truth_topic: str | None,
    ground_truth_frame: str | None,
) -> _CloudSource:
    """The cloud topic, its frame, the ground truth (the file's, else the bag's) and mounting."""
    cloud_topic = choose_topic(reader, topic)
    connections = [c for c in reader.connections if c.topic == cloud_topic]
    cloud_frame = first_frame_id(reader, connections, codec.decode)
    truth, truth_source = truth_file
    if truth is None:
        truth, truth_source = ground_truth_from_bag(
            reader, codec.decode, ground_truth_topic, ground_truth_frame or cloud_frame
        )
    base = settings.base_frame
    T_base_sensor = (
        parse_extrinsic(settings.values['frames.sensor_to_base'])
        if base and base.lstrip('/') != cloud_frame.lstrip('/')
        else None
    )
    return _CloudSource(cloud_topic, connections, cloud_frame, truth, truth_source, T_base_sensor)


def _check_output_apart(output: Path, input_path: Path) -> None:
    """InputError when the output folder would hold or replace the input."""
    if (
        output.resolve() == input_path.resolve()
        or output.resolve() in input_path.resolve().parents
    ):
        raise InputError(f'output {output} would hold or replace the input {input_path}')


def _new_summary(
    input_path: Path, output: Path, source: _CloudSource, storage: str, settings: NodeSettings
) -> ReplaySummary:
    T_base_sensor = source.T_base_sensor
    return ReplaySummary(
        input=str(input_path),
        output=str(output),
        topic=source.topic,
        storage=storage,
        base_frame=settings.base_frame,
        sensor_to_base=T_base_sensor.tolist() if T_base_sensor is not None else None,
        parameters=dict(settings.values),
    )


# ---------------------------------------------------------------------------------------------
# Replay
# ---------------------------------------------------------------------------------------------


def replay(
    input_path: str | Path,
    output_dir: str | Path,
    registrar: RegistrarLike | None = None,
    *,
    topic: str | None = None,
    parameters: str | Path | Mapping[str, Any] | None = None,
    storage: str | None = None,
    ground_truth: str | Path | None = None,
    ground_truth_topic: str | None = None,
    ground_truth_frame: str | None = None,
    overwrite: bool = False,
    progress: bool = False,
    on_frame: Callable[[ReplayedFrame], None] | None = None,
    sensor_to_base: str | None = None,
    deskew: bool | None = None,
) -> ReplaySummary:
    """Replay a bag through the node's tracker and write its outputs (see the module docstring).

    Args:
        input_path: rosbag2 folder, a ``.db3`` / ``.mcap`` file or a ROS 1 ``.bag``.
        output_dir: folder for the outputs; refused if it exists unless ``overwrite``.
        registrar: None builds the node's ROPNet ``Registrar`` from the parameters.
        topic: PointCloud2 topic; None picks the only one.
        parameters: node parameter YAML file or mapping (see :func:`load_parameters`).
        storage: ``sqlite3`` or ``mcap`` for the output bag; None: the input's.
        ground_truth: TUM file of the true sensor poses.
        ground_truth_topic: Odometry or TFMessage topic of the input bag with the true poses;
            None looks for an Odometry topic named like ``ground_truth`` (or the only one).
        ground_truth_frame: child frame of the TF ground truth; None: the cloud's frame.
        overwrite: replace the outputs of an earlier replay in ``output_dir``.
        progress: show a progress bar (frames/s, ETA) on stderr when it is a terminal.
        on_frame: called with the :class:`ReplayedFrame` of each PointCloud2 message.
        sensor_to_base: ``T_base_sensor``, ``'x y z roll pitch yaw'`` or ``'x y z qx qy qz qw'``,
            for ``frames.sensor_to_base`` (``base_frame`` defaults to ``base_link``); None: as is.
        deskew: replaces ``deskew.enabled``; None: the parameters'.

    Returns:
        :class:`ReplaySummary`; ``interrupted`` is set when Ctrl-C stopped it early.

    Raises:
        DatasetError: missing or unreadable input, existing output, unreadable ground truth, or
            a bag damaged half-way (the outputs then hold the frames read before the damage).
        InputError: no or ambiguous PointCloud2 topic, bad parameters or storage.
    """
    input_path, output = Path(input_path), Path(output_dir)
    settings = _replay_settings(parameters, sensor_to_base, deskew, storage)
    truth_file = _ground_truth_file(ground_truth, ground_truth_topic)
    with _opened_bag(input_path) as (reader, codec):
        source = _cloud_source(
            reader, codec, topic, settings, truth_file, ground_truth_topic, ground_truth_frame
        )
        frames = _frame_loop(
            input_path, output, source, storage, registrar, settings, codec, on_frame, overwrite
        )
        start = time.perf_counter()
        failure = run_frames(
            frames, reader, source.connections, output / BAG_NAME, input_path, progress
        )
    return _finish(output, frames, source, settings, failure, time.perf_counter() - start)


def _frame_loop(
    input_path: Path,
    output: Path,
    source: _CloudSource,
    storage: str | None,
    registrar: RegistrarLike | None,
    settings: NodeSettings,
    codec: _Codec,
    on_frame: Callable[[ReplayedFrame], None] | None,
    overwrite: bool,
) -> FrameLoop:
    """The frame loop of the replay, once the output folder is known to be usable and made.

    ``storage`` is the output bag's; None: the input's.
    """
    typestore, decode = codec
    storage = storage or input_storage(input_path)
    _check_output_apart(output, input_path)
    # default_registrar is params.build_registrar: the registrar the node builds.
    registrar = registrar if registrar is not None else default_registrar(settings)
    prepare_output_dir(output, OUTPUT_NAMES, overwrite)
    return FrameLoop(
        FrameTracker(registrar, tracker_config(settings)),
        settings,
        typestore,
        rosbags_message_types(typestore),
        _new_summary(input_path, output, source, storage, settings),
        on_frame,
        decode=decode,
        T_base_sensor=source.T_base_sensor,
    )


def _finish(
    output: Path,
    frames: FrameLoop,
    source: _CloudSource,
    settings: NodeSettings,
    failure: DatasetError | None,
    wall_time_s: float,
) -> ReplaySummary:
    """Complete the summary after ``wall_time_s`` (s) and write everything but the bag.

    Returns:
        The summary.

    Raises:
        DatasetError: the replay stopped early (``failure``); the outputs are written first.
    """
    frames.finish_summary(wall_time_s)
    summary = frames.summary
    summary.error = str(failure) if failure is not None else ''
    truth = to_base(source.truth, source.T_base_sensor) if source.truth is not None else None
    write_outputs(
        output,
        summary,
        frames.trajectory(),
        truth,
        source.truth_source,
        _parameters_yaml(settings),
        failure,
    )
    if failure is not None:
        raise DatasetError(
            f'{failure}; the {summary.frames} frames read before were written to {output}'
        ) from failure
    return summary


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ropnet-replay`` and ``bag_replay``.

    Returns:
        0 on success, 1 on an error (message on stderr), 130 when interrupted.
    """
    prog = Path(sys.argv[0]).name if argv is None and sys.argv and sys.argv[0] else 'ropnet-replay'
    args = build_parser(prog).parse_args(argv)
    try:
        summary = replay(
            args.input,
            args.output,
            topic=args.topic,
            parameters=args.params,
            storage=args.storage,
            ground_truth=args.ground_truth,
            ground_truth_topic=args.ground_truth_topic,
            ground_truth_frame=args.ground_truth_frame,
            overwrite=args.overwrite,
            progress=not args.no_progress,
            sensor_to_base=args.sensor_to_base,
            deskew=False if args.no_deskew else None,
        )
    except RopnetError as err:
        print(f'{prog}: error: {err}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        # Interrupted before the frames were read (e.g. while loading the network).
        return 130
    print(summary_line(summary))
    return 130 if summary.interrupted else 0


if __name__ == '__main__':
    sys.exit(main())
