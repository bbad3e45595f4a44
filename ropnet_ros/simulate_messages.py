"""The simulated bag's topics and frame ids, and each frame's messages (ROS-free).

:func:`_frame_messages` builds a frame's ``PointCloud2`` and ground-truth ``Odometry`` with
:mod:`ropnet_ros.messages`; :mod:`ropnet_ros.simulate` writes them and re-exports the constants.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ropnet_ros.messages import MessageTypes
    from ropnet_ros.simulate import SimulatedFrame

__all__ = ['GROUND_TRUTH_TOPIC', 'POINTS_TOPIC', 'SENSOR_FRAME', 'WORLD_FRAME']

POINTS_TOPIC = '/points'
GROUND_TRUTH_TOPIC = '/ground_truth'
SENSOR_FRAME = 'sensor'
WORLD_FRAME = 'world'


def _frame_messages(
    frame: SimulatedFrame, previous: tuple[int, np.ndarray] | None, types: MessageTypes
) -> tuple[Any, Any]:
    """A frame's ``(PointCloud2, Odometry)``, both stamped with the frame.

    Args:
        frame: the scan.
        previous: stamp (ns) and (4, 4) pose of the previous frame, for the body twist; None
            for the first frame (zero twist).
        types: message classes.
    """
    from ropnet_ros.messages import (
        make_header,
        make_odometry,
        ns_to_stamp_parts,
        twist_from_relative,
    )
    from ropnet_ros.pointcloud2 import to_ros_msg

    sec, nanosec = ns_to_stamp_parts(frame.stamp_ns)
    stamp = types.Time(sec=sec, nanosec=nanosec)
    cloud_msg = to_ros_msg(
        _frame_cloud(frame),
        make_header(types, stamp, SENSOR_FRAME),
        types.PointCloud2,
        types.PointField,
    )
    twist = (
        twist_from_relative(
            np.linalg.inv(previous[1]) @ frame.T_world_sensor,
            (frame.stamp_ns - previous[0]) * 1e-9,
        )
        if previous is not None
        else None
    )
    truth_msg = make_odometry(
        frame.T_world_sensor,
        make_header(types, stamp, WORLD_FRAME),
        SENSOR_FRAME,
        types,
        twist=twist,
    )
    return cloud_msg, truth_msg


def _frame_cloud(frame: SimulatedFrame) -> np.ndarray:
    """(N,) structured x, y, z float32 (m), and ``t`` uint32 (ns after the stamp) with a
    rolling shutter."""
    layout = [('x', np.float32), ('y', np.float32), ('z', np.float32)]
    if frame.times_s is not None:
        layout.append(('t', np.uint32))
    cloud = np.zeros(len(frame.points), dtype=layout)
    cloud['x'], cloud['y'], cloud['z'] = frame.points.T
    if frame.times_s is not None:
        cloud['t'] = np.rint(frame.times_s * 1e9).astype(np.uint32)
    return cloud
