"""The frame loop of a replay: message -> numpy -> tracker -> the node's messages -> output bag."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ropnet_core.deskew import TimeField, guess_time_field, point_times_s
from ropnet_core.errors import DatasetError, InputError, RegistrationError
from ropnet_ros.errors import PointCloud2Error
from ropnet_ros.messages import FrameOutputs, MessageTypes, build_frame_outputs, stamp_to_ns
from ropnet_ros.odometry import FrameTracker, TrackResult, TrackStatus, base_pose
from ropnet_ros.params import NodeSettings
from ropnet_ros.pointcloud2 import cloud_to_xyz, field_names
from ropnet_ros.replay_bag import (
    ODOMETRY_TOPIC,
    OVERLAP_TOPIC,
    READ_ERRORS,
    RELATIVE_TOPIC,
    TF_MESSAGE,
    TF_TOPIC,
    bag_messages,
)
from ropnet_ros.replay_summary import ReplaySummary, incomplete_read, latency_stats
from ropnet_ros.simulate import storage_plugin
from ropnet_ros.trajectory import Trajectory

__all__ = ['FrameLoop', 'ReplayedFrame', 'run_frames', 'time_field_of']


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


class FrameLoop:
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

    def trajectory(self) -> Trajectory:
        """The poses of the frames tracked so far (of the base frame with a mounting)."""
        return Trajectory(
            np.asarray(self.stamps_ns, dtype=np.int64), np.asarray(self.poses).reshape(-1, 4, 4)
        )

    def finish_summary(self, wall_time_s: float) -> None:
        """Fill in the summary's tracker counts, latency and rate after ``wall_time_s`` (s)."""
        summary = self.summary
        summary.wall_time_s = wall_time_s
        summary.invalid = self.tracker.num_invalid
        summary.predicted = self.tracker.num_predicted
        summary.resets = self.tracker.num_resets
        summary.reinitialisations = self.tracker.num_reinitialisations
        summary.latency_s = latency_stats(self.latencies_s)
        summary.frames_per_s = (
            summary.frames / summary.wall_time_s if summary.wall_time_s > 0 else None
        )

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
        except (SerdeError, PointCloud2Error, AttributeError, TypeError, *READ_ERRORS):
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


def run_frames(
    frames: FrameLoop,
    reader: Any,
    connections: list[Any],
    bag_path: Path,
    input_path: Path,
    progress: bool = False,
) -> DatasetError | None:
    """Replay every message of ``connections`` through ``frames`` into a new bag.

    Args:
        frames: the frame loop (its summary counts the messages and names the storage).
        reader: the open input bag.
        connections: the cloud topic's connections of ``reader``.
        bag_path: the output bag, created here.
        input_path: the input bag (named in the errors).
        progress: show a progress bar on stderr when it is a terminal.

    Returns:
        Why the replay stopped before the end (a damaged input, a full output disk, messages
        that could not be read), or None; Ctrl-C sets ``summary.interrupted`` instead. The
        output bag is closed and valid either way.

    Raises:
        DatasetError: the output bag cannot be created or closed.
    """
    from rosbags.rosbag2 import Writer, WriterError

    summary = frames.summary
    num_messages = sum(c.msgcount for c in connections)
    plugin = storage_plugin(summary.storage)
    try:
        with Writer(bag_path, version=9, storage_plugin=plugin) as writer:
            frames.open_output(writer)
            messages = bag_messages(reader, connections)
            failure = _feed(frames, messages, num_messages, bag_path, progress)
            failure = failure or incomplete_read(summary, num_messages, input_path)
    except (WriterError, OSError) as err:
        raise DatasetError(f'cannot write the output bag {bag_path}: {err}') from err
    return failure


def _feed(
    frames: FrameLoop,
    messages: Iterator[tuple[Any, int, bytes]],
    num_messages: int,
    bag_path: Path,
    progress: bool,
) -> DatasetError | None:
    """Every message through ``frames`` (output bag open), with a progress bar on a terminal."""
    from rosbags.rosbag2 import WriterError
    from tqdm import tqdm

    failure: DatasetError | None = None
    bar = tqdm(
        total=num_messages,
        unit='frame',
        desc='replay',
        # A bar only on a terminal: piped or logged output gets no control codes.
        disable=not (progress and sys.stderr.isatty()),
        dynamic_ncols=True,
    )
    try:
        for connection, timestamp, data in messages:
            bar.update()
            status = frames.handle(connection.msgtype, timestamp, data)
            bar.set_postfix(status=status, refresh=False)
    except KeyboardInterrupt:
        frames.summary.interrupted = True
    except DatasetError as err:
        # Leave the with-block normally: the output bag is closed and stays valid.
        failure = err
    except (WriterError, OSError) as err:
        # A full output disk: the same, or the Writer would abort the whole bag.
        failure = DatasetError(f'cannot write the output bag {bag_path}: {err}')
    finally:
        bar.close()
    return failure
