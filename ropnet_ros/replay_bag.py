"""Reading the input bag of a replay: open it, choose the cloud topic, its messages, ground truth.

A rosbag2 (a folder, or a ``.db3``/``.mcap`` file) is read with ``rosbags.rosbag2.Reader``, a ROS 1
``.bag`` with ``rosbags.highlevel.AnyReader``; low-level failures of a damaged bag come out as
:class:`ropnet_core.errors.DatasetError`. Also the names of the node's topics that a replay writes.
"""

from __future__ import annotations

import sqlite3
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ropnet_core.errors import DatasetError, InputError
from ropnet_ros.messages import stamp_to_ns
from ropnet_ros.trajectory import Trajectory

__all__ = [
    'NODE_NAME',
    'ODOMETRY',
    'ODOMETRY_TOPIC',
    'OVERLAP_TOPIC',
    'POINTCLOUD2',
    'READ_ERRORS',
    'RELATIVE_TOPIC',
    'ROS1_SUFFIX',
    'TF_MESSAGE',
    'TF_TOPIC',
    'bag_messages',
    'choose_topic',
    'first_frame_id',
    'ground_truth_from_bag',
    'input_storage',
    'open_reader',
    'reader_errors',
]

NODE_NAME = 'register_node'
POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
ODOMETRY = 'nav_msgs/msg/Odometry'
TF_MESSAGE = 'tf2_msgs/msg/TFMessage'
RELATIVE_TOPIC = f'/{NODE_NAME}/relative_transform'
ODOMETRY_TOPIC = f'/{NODE_NAME}/odometry'
OVERLAP_TOPIC = f'/{NODE_NAME}/overlap_cloud'
TF_TOPIC = '/tf'
ROS1_SUFFIX = '.bag'
READ_ERRORS = (sqlite3.Error, struct.error, OSError, EOFError, ValueError, KeyError)
"""Low-level failures of a damaged bag while its messages are read (wrapped in DatasetError)."""


def reader_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError

    return (ReaderError, Reader1Error, AnyReaderError)


def open_reader(path: Path, typestore: Any) -> tuple[Any, Callable[[bytes, str], Any]]:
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
    except (*reader_errors(), FileNotFoundError, *READ_ERRORS) as err:
        raise DatasetError(f'cannot open the bag {path}: {err}') from err
    return reader, typestore.deserialize_cdr


def input_storage(path: Path) -> str:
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


def choose_topic(reader: Any, topic: str | None) -> str:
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


def bag_messages(reader: Any, connections: list[Any]) -> Iterator[tuple[Any, int, bytes]]:
    """The reader's messages; a damaged bag raises DatasetError instead of a low-level error."""
    errors = reader_errors()
    iterator = reader.messages(connections=connections)
    while True:
        try:
            item = next(iterator)
        except StopIteration:
            return
        except (*errors, *READ_ERRORS) as err:
            raise DatasetError(f'the bag {reader.path} is damaged: {err!r}') from err
        yield item


def _is_ground_truth_name(topic: str) -> bool:
    name = topic.lower().replace('-', '_')
    return 'ground_truth' in name or 'groundtruth' in name or name.endswith('/gt')


def ground_truth_from_bag(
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
    for connection, _, data in bag_messages(reader, connections):
        try:
            msg = decode(data, connection.msgtype)
        except (SerdeError, *READ_ERRORS):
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


def first_frame_id(
    reader: Any, connections: list[Any], decode: Callable[[bytes, str], Any]
) -> str:
    """``header.frame_id`` of the first readable cloud ('' when none is)."""
    from rosbags.serde import SerdeError

    for connection, _, data in bag_messages(reader, connections):
        try:
            return str(decode(data, connection.msgtype).header.frame_id)
        except (SerdeError, *READ_ERRORS):
            continue
    return ''
