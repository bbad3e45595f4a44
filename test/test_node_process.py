"""The installed ``register_node`` executable, as a separate process, over DDS.

Starts the console script that ``pip install`` put beside this interpreter (the one
``ros2 run`` would start after ``colcon build``), publishes clouds of a synthetic scene moved by
known steps, and receives its odometry: stamps equal the inputs and the motion is recovered.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from ropnet_core.checkpoint import default_checkpoint_path
from ropnet_ros.pointcloud2 import to_ros_msg

EXECUTABLE = Path(sys.executable).with_name('register_node')
STEP_M = 0.03
"""Motion of the sensor along x between frames (m)."""


def room_scan(offset_x: float, rng: np.random.Generator) -> np.ndarray:
    """(N,) structured xyz float32: the faces of three boxes, seen from a sensor at offset_x."""
    boxes = [
        ((0.0, 0.0, 0.0), (2.0, 1.5, 1.0)),
        ((0.5, -0.4, 0.1), (0.3, 0.5, 0.4)),
        ((-0.6, 0.5, -0.2), (0.4, 0.2, 0.6)),
    ]
    points = []
    for centre, half in boxes:
        for axis in range(3):
            for sign in (-1.0, 1.0):
                face = rng.uniform(-1, 1, size=(700, 3)) * half + centre
                face[:, axis] = centre[axis] + sign * half[axis]
                points.append(face)
    xyz = np.concatenate(points) - (offset_x, 0.0, 0.0)
    cloud = np.zeros(len(xyz), dtype=[('x', '<f4'), ('y', '<f4'), ('z', '<f4')])
    cloud['x'], cloud['y'], cloud['z'] = xyz.T
    return cloud


@pytest.mark.skipif(not EXECUTABLE.exists(), reason=f'{EXECUTABLE} is not installed')
@pytest.mark.skipif(not default_checkpoint_path().is_file(), reason='no packaged checkpoint')
def test_installed_executable_registers_clouds_over_dds() -> None:
    domain = 150 + os.getpid() % 80
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), OMP_NUM_THREADS='1')
    process = subprocess.Popen(
        [str(EXECUTABLE), '--ros-args', '-p', 'publish_tf:=false'],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        node = Node('probe', context=context)
        received: list[Odometry] = []
        node.create_subscription(Odometry, '/register_node/odometry', received.append, 10)
        publisher = node.create_publisher(PointCloud2, '/points', 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)

        def spin_until(predicate, timeout_s: float) -> bool:
            deadline = time.monotonic() + timeout_s
            while not predicate() and time.monotonic() < deadline:
                assert process.poll() is None, process.stdout.read()
                executor.spin_once(timeout_sec=0.05)
            return predicate()

        assert spin_until(lambda: publisher.get_subscription_count() > 0, 120.0), (
            'register_node never subscribed to /points'
        )
        rng = np.random.default_rng(0)
        stamps = []
        for i in range(4):
            stamp_ns = (1_000 + i) * 100_000_000
            header = Header(frame_id='sensor')
            header.stamp.sec, header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
            publisher.publish(
                to_ros_msg(room_scan(i * STEP_M, rng), header, PointCloud2, PointField)
            )
            stamps.append(stamp_ns)
            # One frame at a time: the node keeps only the newest while it works.
            spin_until(lambda n=i: len(received) > n, 30.0)
        assert spin_until(lambda: len(received) >= 3, 60.0), f'{len(received)} odometry messages'
        executor.shutdown()
    finally:
        rclpy.shutdown(context=context)
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
    got = {m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec: m for m in received}
    assert set(got) <= set(stamps)
    first, last = got[min(got)], got[max(got)]
    frames_moved = stamps.index(max(got)) - stamps.index(min(got))
    assert last.header.frame_id == 'odom'
    assert first.pose.pose.position.x == pytest.approx(0.0, abs=1e-9)
    assert last.pose.pose.position.x == pytest.approx(frames_moved * STEP_M, abs=0.01)
    assert process.returncode == 0
