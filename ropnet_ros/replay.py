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

import argparse
import dataclasses
import json
import math
import sqlite3
import struct
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ropnet_core.deskew import TimeField, guess_time_field, point_times_s
from ropnet_core.errors import DatasetError, InputError, RegistrationError, RopnetError
from ropnet_ros.errors import PointCloud2Error
from ropnet_ros.messages import (
    FrameOutputs,
    MessageTypes,
    build_frame_outputs,
    rosbags_message_types,
    stamp_to_ns,
)
from ropnet_ros.odometry import (
    FrameTracker,
    RegistrarLike,
    TrackResult,
    TrackStatus,
    base_pose,
    parse_extrinsic,
)
from ropnet_ros.params import NodeSettings, nested_defaults, tracker_config
from ropnet_ros.params import build_registrar as default_registrar
from ropnet_ros.pointcloud2 import cloud_to_xyz, field_names
from ropnet_ros.simulate import prepare_output_dir, storage_plugin
from ropnet_ros.trajectory import (
    Trajectory,
    absolute_trajectory_error,
    associate,
    plot_errors,
    plot_trajectories,
    read_tum,
    relative_pose_error,
    write_tum,
)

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

NODE_NAME = 'register_node'
POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
ODOMETRY = 'nav_msgs/msg/Odometry'
TF_MESSAGE = 'tf2_msgs/msg/TFMessage'
RELATIVE_TOPIC = f'/{NODE_NAME}/relative_transform'
ODOMETRY_TOPIC = f'/{NODE_NAME}/odometry'
OVERLAP_TOPIC = f'/{NODE_NAME}/overlap_cloud'
TF_TOPIC = '/tf'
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
"""Everything :func:`replay` may create inside the output folder."""
STORAGES = ('sqlite3', 'mcap')
ROS1_SUFFIX = '.bag'
DEFAULT_BASE_FRAME = 'base_link'
"""``base_frame`` of a replay given ``--sensor-to-base`` without one."""
_READ_ERRORS = (sqlite3.Error, struct.error, OSError, EOFError, ValueError, KeyError)
"""Low-level failures of a damaged bag while its messages are read (wrapped in DatasetError)."""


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


# ---------------------------------------------------------------------------------------------
# Input bag
# ---------------------------------------------------------------------------------------------


def _reader_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError

    return (ReaderError, Reader1Error, AnyReaderError)


def _open_reader(path: Path, typestore: Any) -> tuple[Any, Callable[[bytes, str], Any]]:
    """The open reader and its message decoder ``(data, msgtype) -> message``.

    A rosbag2 is read with ``rosbags.rosbag2.Reader`` and decoded with the ROS 2 typestore; a
    ROS 1 ``.bag`` with ``rosbags.highlevel.AnyReader``, which decodes with the message
    definitions stored in the bag (ROS 1 headers carry a ``seq`` the ROS 2 types lack).
    """
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader

    if not path.exists():
        raise DatasetError(f'input bag {path} does not exist')
    try:
        if path.suffix == ROS1_SUFFIX and path.is_file():
            reader = AnyReader([path], default_typestore=typestore)
            reader.open()
            # AnyReader has no single path; the error messages name the file.
            reader.path = path
            return reader, reader.deserialize
        reader = Reader(path)
        reader.open()
    except (*_reader_errors(), FileNotFoundError, *_READ_ERRORS) as err:
        raise DatasetError(f'cannot open the bag {path}: {err}') from err
    return reader, typestore.deserialize_cdr


def _input_storage(path: Path) -> str:
    if path.is_file() and path.suffix == ROS1_SUFFIX:
        return 'sqlite3'
    if path.is_file():
        return 'mcap' if path.suffix == '.mcap' else 'sqlite3'
    try:
        info = yaml.safe_load((path / 'metadata.yaml').read_text(encoding='utf-8'))
        identifier = info['rosbag2_bagfile_information']['storage_identifier']
    except (OSError, KeyError, TypeError, yaml.YAMLError):
        identifier = ''
    return 'mcap' if identifier == 'mcap' else 'sqlite3'


def _choose_topic(reader: Any, topic: str | None) -> str:
    clouds = sorted({c.topic for c in reader.connections if c.msgtype == POINTCLOUD2})
    if topic is not None:
        if topic not in clouds:
            known = sorted({f'{c.topic} ({c.msgtype})' for c in reader.connections})
            raise InputError(
                f'topic {topic!r} is not a {POINTCLOUD2} topic of the bag; '
                f'PointCloud2 topics: {clouds}; all topics: {known}'
            )
        return topic
    if not clouds:
        known = sorted({f'{c.topic} ({c.msgtype})' for c in reader.connections})
        raise InputError(f'the bag has no {POINTCLOUD2} topic; topics: {known}')
    if len(clouds) > 1:
        raise InputError(
            f'the bag has several {POINTCLOUD2} topics, choose one with --topic: {clouds}'
        )
    return clouds[0]


def _messages(reader: Any, connections: list[Any]) -> Iterator[tuple[Any, int, bytes]]:
    """The reader's messages; a damaged bag raises DatasetError instead of a low-level error."""
    errors = _reader_errors()
    iterator = reader.messages(connections=connections)
    while True:
        try:
            item = next(iterator)
        except StopIteration:
            return
        except (*errors, *_READ_ERRORS) as err:
            raise DatasetError(f'the bag {reader.path} is damaged: {err!r}') from err
        yield item


def _is_ground_truth_name(topic: str) -> bool:
    name = topic.lower().replace('-', '_')
    return 'ground_truth' in name or 'groundtruth' in name or name.endswith('/gt')


def _ground_truth_from_bag(
    reader: Any, decode: Callable[[bytes, str], Any], topic: str | None, child_frame: str
) -> tuple[Trajectory | None, str]:
    """Ground truth held in the input bag, and where it came from ('' when there is none)."""
    from rosbags.serde import SerdeError

    if topic is None:
        odometry = sorted({c.topic for c in reader.connections if c.msgtype == ODOMETRY})
        named = [t for t in odometry if _is_ground_truth_name(t)]
        candidates = named or [t for t in odometry if t != ODOMETRY_TOPIC]
        if len(candidates) != 1:
            return None, ''
        topic = candidates[0]
    connections = [c for c in reader.connections if c.topic == topic]
    if not connections:
        raise InputError(f'ground-truth topic {topic!r} is not in the bag')
    msgtype = connections[0].msgtype
    if msgtype not in (ODOMETRY, TF_MESSAGE):
        raise InputError(
            f'ground-truth topic {topic!r} is a {msgtype}; expected {ODOMETRY} or {TF_MESSAGE}'
        )
    poses: dict[int, np.ndarray] = {}
    for connection, _, data in _messages(reader, connections):
        try:
            msg = decode(data, connection.msgtype)
        except (SerdeError, *_READ_ERRORS):
            continue
        if msgtype == ODOMETRY:
            pose = msg.pose.pose
            poses[stamp_to_ns(msg.header.stamp)] = _pose_matrix(pose.position, pose.orientation)
        else:
            for transform in msg.transforms:
                if transform.child_frame_id.lstrip('/') == child_frame.lstrip('/'):
                    poses[stamp_to_ns(transform.header.stamp)] = _pose_matrix(
                        transform.transform.translation, transform.transform.rotation
                    )
    if not poses:
        raise InputError(
            f'ground-truth topic {topic!r} holds no pose'
            + (f' of frame {child_frame!r}' if msgtype == TF_MESSAGE else '')
        )
    stamps = sorted(poses)
    return Trajectory(
        np.asarray(stamps, dtype=np.int64), np.stack([poses[s] for s in stamps])
    ), f'topic {topic}'


def _pose_matrix(position: Any, orientation: Any) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    pose = np.eye(4)
    quaternion = [orientation.x, orientation.y, orientation.z, orientation.w]
    if np.linalg.norm(quaternion) > 1e-12:
        pose[:3, :3] = Rotation.from_quat(quaternion).as_matrix()
    pose[:3, 3] = (position.x, position.y, position.z)
    return pose


# ---------------------------------------------------------------------------------------------
# Summary
# ---------------------------------------------------------------------------------------------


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


def _latency_stats(latencies: list[float]) -> dict[str, float | None]:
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


def _evaluate(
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


# ---------------------------------------------------------------------------------------------
# Replay
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayedFrame:
    """One PointCloud2 message of a replay, as given to the ``on_frame`` callback.

    Attributes:
        index: message number from 0, in bag order.
        stamp_ns: the cloud's ``header.stamp`` (ns); the bag timestamp of a malformed message.
        status: ``first``, ``ok``, ``predicted``, ``invalid`` or ``reset`` (:class:`TrackStatus`
            values), or ``malformed`` / ``refused`` for a message that was skipped.
        result: the tracker's result; None for a skipped message.
        latency_s: processing time of the message (s): conversion, tracking, output messages.
    """

    index: int
    stamp_ns: int
    status: str
    result: TrackResult | None
    latency_s: float


class _FrameLoop:
    """Per-frame work of a replay: message -> numpy -> tracker -> the node's messages -> bag.

    Args:
        tracker: the node's tracker.
        settings: the node's parameters.
        typestore: rosbags typestore (deserialises the input, serialises the output).
        types: message classes of ``typestore``.
        summary: counters updated per message.
        on_frame: called with every message's :class:`ReplayedFrame`, or None.
        decode: ``(data, msgtype) -> message`` of the input bag; None: ``typestore``'s CDR.
        T_base_sensor: (4, 4) mounting of the cloud's frame on ``base_frame``; None: the
            trajectory is the cloud frame's.
    """

    def __init__(
        self,
        tracker: FrameTracker,
        settings: NodeSettings,
        typestore: Any,
        types: MessageTypes,
        summary: ReplaySummary,
        on_frame: Callable[[ReplayedFrame], None] | None = None,
        decode: Callable[[bytes, str], Any] | None = None,
        T_base_sensor: np.ndarray | None = None,
    ) -> None:
        self.tracker = tracker
        self.decode = decode or typestore.deserialize_cdr
        self.T_base_sensor = T_base_sensor
        self._time_fields: dict[tuple[str, ...], TimeField | None] = {}
        self.settings = settings
        self.typestore = typestore
        self.types = types
        self.summary = summary
        self.on_frame = on_frame
        self.stamps_ns: list[int] = []
        """Stamps of the trajectory (strictly increasing: a frame stamped at or before the
        previous one is tracked and written to the bag but left out of the TUM file)."""
        self.poses: list[np.ndarray] = []
        self.latencies_s: list[float] = []
        self._previous_frame = ''
        self._writer: Any = None
        self._connections: dict[str, tuple[Any, str]] = {}

    def open_output(self, writer: Any) -> None:
        """Add the output topics to the open ``writer``."""
        self._writer = writer
        topics = {
            'relative': (RELATIVE_TOPIC, self.types.TransformStamped.__msgtype__),
            'odometry': (ODOMETRY_TOPIC, self.types.Odometry.__msgtype__),
            'tf': (TF_TOPIC, TF_MESSAGE),
            'overlap': (OVERLAP_TOPIC, self.types.PointCloud2.__msgtype__),
        }
        self._connections = {
            name: (writer.add_connection(topic, msgtype, typestore=self.typestore), msgtype)
            for name, (topic, msgtype) in topics.items()
        }

    def handle(self, msgtype: str, timestamp_ns: int, data: bytes) -> str:
        """Process one serialised PointCloud2; returns the frame's status (or why it was not)."""
        from rosbags.serde import SerdeError

        self.summary.messages += 1
        start = time.perf_counter()
        try:
            msg = self.decode(data, msgtype)
            time_field = self._time_field(msg)
            cloud = cloud_to_xyz(
                msg,
                dtype=np.float32,
                extra=(time_field.name,) if time_field is not None else (),
                remove_zeros=True,
            )
            stamp_ns = stamp_to_ns(msg.header.stamp)
        except (SerdeError, PointCloud2Error, AttributeError, TypeError, *_READ_ERRORS):
            self.summary.malformed += 1
            return self._report(timestamp_ns, 'malformed', None, time.perf_counter() - start)
        times_s = (
            point_times_s(cloud.extra[time_field.name], time_field, stamp_ns)
            if time_field is not None
            else None
        )
        try:
            result = self.tracker.process(cloud.points, stamp_ns, times_s)
        except (InputError, RegistrationError):
            self.summary.refused += 1
            return self._report(stamp_ns, 'refused', None, time.perf_counter() - start)

        # The node's policy: a frame whose overlap cloud cannot be built still gets its pose out.
        outputs = build_frame_outputs(
            result,
            result.points[:, :3] if result.points is not None else cloud.points,
            msg.header.stamp,
            str(msg.header.frame_id),
            self._previous_frame,
            self.settings,
            self.types,
            T_base_sensor=self.T_base_sensor,
        )
        self._previous_frame = outputs.reference_frame
        self._write(outputs, timestamp_ns)
        latency_s = time.perf_counter() - start
        self.latencies_s.append(latency_s)

        if not self.stamps_ns or stamp_ns > self.stamps_ns[-1]:
            self.stamps_ns.append(stamp_ns)
            self.poses.append(base_pose(result.T_odom_current, self.T_base_sensor))
        self.summary.frames += 1
        self.summary.deskewed += result.deskewed
        self.summary.registered += result.status is TrackStatus.OK
        return self._report(stamp_ns, result.status.value, result, latency_s)

    def _time_field(self, msg: Any) -> TimeField | None:
        """The per-point time field of the message's layout (found once per layout), or None."""
        values = self.settings.values
        if not values['deskew.enabled']:
            return None
        names = tuple(field_names(msg))
        if names not in self._time_fields:
            field_ = time_field_of(names, values)
            self._time_fields[names] = field_
            if field_ is not None and not self.summary.time_field:
                self.summary.time_field = f'{field_.name} ({field_.unit}, {field_.base})'
        return self._time_fields[names]

    def _report(
        self, stamp_ns: int, status: str, result: TrackResult | None, latency_s: float
    ) -> str:
        if self.on_frame is not None:
            self.on_frame(
                ReplayedFrame(
                    index=self.summary.messages - 1,
                    stamp_ns=stamp_ns,
                    status=status,
                    result=result,
                    latency_s=latency_s,
                )
            )
        return status

    def _write(self, outputs: FrameOutputs, timestamp_ns: int) -> None:
        for name, message in outputs.messages().items():
            if name == 'tf':
                message = self.typestore.types[TF_MESSAGE](transforms=[message])
            connection, msgtype = self._connections[name]
            self._writer.write(
                connection, timestamp_ns, self.typestore.serialize_cdr(message, msgtype)
            )


def time_field_of(names: Sequence[str], values: Mapping[str, Any]) -> TimeField | None:
    """The per-point time field a cloud with field ``names`` is deskewed with under the node's
    ``deskew.*`` parameters (dotted ``values``), or None."""
    return guess_time_field(
        names, values['deskew.time_field'], values['deskew.time_unit'], values['deskew.time_base']
    )


def _with_extrinsic(settings: NodeSettings, sensor_to_base: str | None) -> NodeSettings:
    """``settings`` with ``--sensor-to-base`` in ``frames.sensor_to_base`` (and a base frame)."""
    if sensor_to_base is None:
        return settings
    values = dict(settings.values)
    values['frames.sensor_to_base'] = sensor_to_base
    values['base_frame'] = values['base_frame'] or DEFAULT_BASE_FRAME
    return NodeSettings.from_values(values)


def _to_base(truth: Trajectory, T_base_sensor: np.ndarray | None) -> Trajectory:
    """Sensor poses ``T_world_sensor`` as base poses ``T_world_sensor @ X^-1``."""
    if T_base_sensor is None:
        return truth
    return Trajectory(truth.stamps_ns, truth.poses @ np.linalg.inv(T_base_sensor))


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
        registrar: registrar to use; None builds the node's ROPNet ``Registrar`` from the
            parameters.
        topic: PointCloud2 topic; None picks the only one.
        parameters: node parameter YAML file or mapping (see :func:`load_parameters`).
        storage: ``sqlite3`` or ``mcap`` for the output bag; None: the input's.
        ground_truth: TUM file of the true sensor poses.
        ground_truth_topic: Odometry or TFMessage topic of the input bag with the true poses;
            None looks for an Odometry topic named like ``ground_truth`` (or the only one).
        ground_truth_frame: child frame of the TF ground truth; None: the cloud's frame.
        overwrite: replace the outputs of an earlier replay in ``output_dir``.
        progress: show a progress bar (frames/s, ETA) on stderr when it is a terminal.
        on_frame: called after each PointCloud2 message with its :class:`ReplayedFrame` (e.g.
            to print a per-frame table).
        sensor_to_base: ``T_base_sensor`` as ``'x y z roll pitch yaw'`` or
            ``'x y z qx qy qz qw'`` (replaces ``frames.sensor_to_base``; ``base_frame``
            defaults to ``base_link``); None: the parameters'.
        deskew: replaces ``deskew.enabled``; None: the parameters'.

    Returns:
        :class:`ReplaySummary`; ``interrupted`` is set when Ctrl-C stopped it early.

    Raises:
        DatasetError: missing or unreadable input, existing output, unreadable ground truth, or
            a bag damaged half-way (the outputs then hold the frames read before the damage).
        InputError: no or ambiguous PointCloud2 topic, bad parameters or storage.
    """
    from rosbags.rosbag2 import Writer, WriterError
    from rosbags.typesys import Stores, get_typestore
    from tqdm import tqdm

    input_path, output = Path(input_path), Path(output_dir)
    settings = _with_extrinsic(load_parameters(parameters), sensor_to_base)
    if deskew is not None:
        settings = NodeSettings.from_values({**settings.values, 'deskew.enabled': bool(deskew)})
    if storage is not None:
        storage_plugin(storage)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    types = rosbags_message_types(typestore)
    if ground_truth is not None and ground_truth_topic is not None:
        raise InputError('give the ground truth as a file or as a topic, not both')
    truth = read_tum(ground_truth) if ground_truth is not None else None
    truth_source = f'file {ground_truth}' if ground_truth is not None else ''

    reader, decode = _open_reader(input_path, typestore)
    try:
        cloud_topic = _choose_topic(reader, topic)
        cloud_connections = [c for c in reader.connections if c.topic == cloud_topic]
        num_messages = sum(c.msgcount for c in cloud_connections)
        cloud_frame = _first_frame_id(reader, cloud_connections, decode)
        if truth is None:
            truth, truth_source = _ground_truth_from_bag(
                reader, decode, ground_truth_topic, ground_truth_frame or cloud_frame
            )
        base = settings.base_frame
        T_base_sensor = (
            parse_extrinsic(settings.values['frames.sensor_to_base'])
            if base and base.lstrip('/') != cloud_frame.lstrip('/')
            else None
        )
        storage = storage or _input_storage(input_path)
        if (
            output.resolve() == input_path.resolve()
            or output.resolve() in input_path.resolve().parents
        ):
            raise InputError(f'output {output} would hold or replace the input {input_path}')
        # default_registrar is params.build_registrar: the registrar the node builds.
        registrar = registrar if registrar is not None else default_registrar(settings)
        prepare_output_dir(output, OUTPUT_NAMES, overwrite)

        summary = ReplaySummary(
            input=str(input_path),
            output=str(output),
            topic=cloud_topic,
            storage=storage,
            base_frame=base,
            sensor_to_base=T_base_sensor.tolist() if T_base_sensor is not None else None,
            parameters=dict(settings.values),
        )
        frames = _FrameLoop(
            FrameTracker(registrar, tracker_config(settings)),
            settings,
            typestore,
            types,
            summary,
            on_frame,
            decode=decode,
            T_base_sensor=T_base_sensor,
        )
        failure: DatasetError | None = None
        start = time.perf_counter()
        bag_path = output / BAG_NAME
        try:
            with Writer(bag_path, version=9, storage_plugin=storage_plugin(storage)) as writer:
                frames.open_output(writer)
                bar = tqdm(
                    total=num_messages,
                    unit='frame',
                    desc='replay',
                    # A bar only on a terminal: piped or logged output gets no control codes.
                    disable=not (progress and sys.stderr.isatty()),
                    dynamic_ncols=True,
                )
                try:
                    for connection, timestamp, data in _messages(reader, cloud_connections):
                        bar.update()
                        status = frames.handle(connection.msgtype, timestamp, data)
                        bar.set_postfix(status=status, refresh=False)
                except KeyboardInterrupt:
                    summary.interrupted = True
                except DatasetError as err:
                    # Leave the with-block normally: the output bag is closed and stays valid.
                    failure = err
                except (WriterError, OSError) as err:
                    # A full output disk: the same, or the Writer would abort the whole bag.
                    failure = DatasetError(f'cannot write the output bag {bag_path}: {err}')
                finally:
                    bar.close()
                failure = failure or _incomplete_read(summary, num_messages, input_path)
        except (WriterError, OSError) as err:
            raise DatasetError(f'cannot write the output bag {bag_path}: {err}') from err
    finally:
        reader.close()

    summary.wall_time_s = time.perf_counter() - start
    summary.invalid = frames.tracker.num_invalid
    summary.predicted = frames.tracker.num_predicted
    summary.resets = frames.tracker.num_resets
    summary.reinitialisations = frames.tracker.num_reinitialisations
    summary.latency_s = _latency_stats(frames.latencies_s)
    summary.frames_per_s = (
        summary.frames / summary.wall_time_s if summary.wall_time_s > 0 else None
    )
    summary.error = str(failure) if failure is not None else ''
    estimate = Trajectory(
        np.asarray(frames.stamps_ns, dtype=np.int64), np.asarray(frames.poses).reshape(-1, 4, 4)
    )
    try:
        write_tum(output / TUM_NAME, estimate)
        (output / PARAMETERS_NAME).write_text(_parameters_yaml(settings), encoding='utf-8')
        summary.files = {
            'bag': str(bag_path),
            'trajectory': str(output / TUM_NAME),
            'summary': str(output / SUMMARY_NAME),
            'parameters': str(output / PARAMETERS_NAME),
        }
        if truth is not None:
            summary.ground_truth = _evaluate(
                estimate, _to_base(truth, T_base_sensor), truth_source, output, summary.files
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
    if failure is not None:
        raise DatasetError(
            f'{failure}; the {summary.frames} frames read before were written to {output}'
        ) from failure
    return summary


def _incomplete_read(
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


def _first_frame_id(
    reader: Any, connections: list[Any], decode: Callable[[bytes, str], Any]
) -> str:
    """``header.frame_id`` of the first readable cloud ('' when none is)."""
    from rosbags.serde import SerdeError

    for connection, _, data in _messages(reader, connections):
        try:
            return str(decode(data, connection.msgtype).header.frame_id)
        except (SerdeError, *_READ_ERRORS):
            continue
    return ''


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def _parser(prog: str) -> argparse.ArgumentParser:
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


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ropnet-replay`` and ``bag_replay``.

    Returns:
        0 on success, 1 on an error (message on stderr), 130 when interrupted.
    """
    prog = Path(sys.argv[0]).name if argv is None and sys.argv and sys.argv[0] else 'ropnet-replay'
    args = _parser(prog).parse_args(argv)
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
    print(line)
    return 130 if summary.interrupted else 0


if __name__ == '__main__':
    sys.exit(main())
