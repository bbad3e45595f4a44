"""The frames ``bench_node.py`` feeds the node: the simulator's street swept by a spinning LiDAR
sized to a number of points, as rclpy messages, and the order a live publisher cycles them in.
"""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from ropnet_ros.messages import ns_to_stamp_parts
from ropnet_ros.pointcloud2 import to_ros_msg
from ropnet_ros.scenes import SpinningLidar, scan, street_scenario

FRAME_ID = 'lidar'
SPEED_M_S = 3.0
"""Street drive speed (m/s), the scenario's default."""


def lidar_for(size: int, seed: int) -> SpinningLidar:
    """A spinning LiDAR whose street scans hold at least about ``size`` points.

    Args:
        size: wanted points per frame.
        seed: street layout seed of the probe scan.
    """
    beams = 32 if size < 60_000 else 64
    probe = street_scenario(
        seed, duration_s=1.0, sensor=SpinningLidar(num_beams=beams, num_azimuths=512)
    )
    hits = len(scan(probe.scene, probe.sensor, probe.pose_at(0.0), np.random.default_rng(seed)))
    hit_fraction = max(hits / (beams * 512), 0.05)
    # 5 % spare: the hit fraction changes along the drive.
    azimuths = math.ceil(1.05 * size / (beams * hit_fraction))
    return SpinningLidar(num_beams=beams, num_azimuths=azimuths)


def street_frames(size: int, count: int, rate_hz: float, seed: int) -> list[np.ndarray]:
    """``count`` consecutive street scans at ``rate_hz``, each cut to ``size`` points.

    Returns:
        (size, 3) float32 points in the sensor frame (m) per frame; a frame with fewer hits
        keeps them all.
    """
    sensor = lidar_for(size, seed)
    scenario = street_scenario(seed, duration_s=count / rate_hz, sensor=sensor)
    rng = np.random.default_rng([seed, size])
    frames = []
    for index in range(count):
        points = scan(scenario.scene, sensor, scenario.pose_at(index / rate_hz), rng)
        if len(points) > size:
            points = points[np.sort(rng.choice(len(points), size, replace=False))]
        frames.append(np.ascontiguousarray(points))
    return frames


def cloud_message(points: np.ndarray, stamp_ns: int) -> PointCloud2:
    """An rclpy ``PointCloud2`` (x, y, z float32) of (N, 3) points stamped ``stamp_ns``."""
    cloud = np.zeros(len(points), dtype=[('x', np.float32), ('y', np.float32), ('z', np.float32)])
    cloud['x'], cloud['y'], cloud['z'] = points.T
    sec, nanosec = ns_to_stamp_parts(stamp_ns)
    header = Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=FRAME_ID)
    return to_ros_msg(cloud, header, PointCloud2, PointField)


def ping_pong(count: int) -> list[int]:
    """Frame order 0, 1, ..., count-1, count-2, ..., 1 (one period; repeat it)."""
    forward = list(range(count))
    return forward + forward[-2:0:-1]
