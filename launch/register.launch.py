"""Launch ``register_node`` with a parameter file, a points topic, a preset and optionally RViz.

Examples::

    ros2 launch ropnet_ros register.launch.py points:=/ouster/points preset:=lidar \
        base_frame:=base_link
    ros2 launch ropnet_ros register.launch.py points:=/camera/depth/points preset:=depth_camera \
        params_file:=/path/to/my_params.yaml rviz:=true

Arguments:
    params_file: node parameter YAML (default: the installed config/register_node.yaml).
    points: the sensor_msgs/PointCloud2 topic remapped onto the node's ``points``.
    preset: ``default`` (the file as it is), ``lidar`` or ``depth_camera``: the installed
        config/lidar.yaml or config/depth_camera.yaml set on top of the file (see
        :data:`PRESETS`).
    odom_frame, base_frame: REP-105 frames; ``base_frame`` empty: the cloud's frame.
    rviz: also start RViz with the installed rviz/register.rviz.
"""

from __future__ import annotations

import os

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = 'ropnet_ros'

PRESETS = {
    'default': '',
    'lidar': 'lidar.yaml',
    'depth_camera': 'depth_camera.yaml',
}
"""Preset name -> parameter file of the installed config/ set on top of ``params_file`` ('':
none). Each file holds only the parameters it changes and says how their values were chosen;
``ropnet-replay --params config/lidar.yaml`` replays a bag with the same values."""


def _register_node(context, *args, **kwargs):
    preset = LaunchConfiguration('preset').perform(context)
    if preset not in PRESETS:
        raise RuntimeError(f'unknown preset {preset!r}; choose one of {sorted(PRESETS)}')
    frames = {
        'odom_frame': LaunchConfiguration('odom_frame').perform(context),
        'base_frame': LaunchConfiguration('base_frame').perform(context),
    }
    parameters = [LaunchConfiguration('params_file')]
    if PRESETS[preset]:
        share = FindPackageShare(PACKAGE).perform(context)
        parameters.append(os.path.join(share, 'config', PRESETS[preset]))
    return [
        Node(
            package=PACKAGE,
            executable='register_node',
            name='register_node',
            output='screen',
            parameters=[*parameters, frames],
            remappings=[('points', LaunchConfiguration('points'))],
        )
    ]


def generate_launch_description() -> LaunchDescription:
    share = FindPackageShare(PACKAGE)
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                'params_file',
                default_value=PathJoinSubstitution([share, 'config', 'register_node.yaml']),
                description='node parameter YAML',
            ),
            DeclareLaunchArgument(
                'points', default_value='/points', description='PointCloud2 input topic'
            ),
            DeclareLaunchArgument(
                'preset',
                default_value='default',
                choices=sorted(PRESETS),
                description='parameters set on top of params_file',
            ),
            DeclareLaunchArgument('odom_frame', default_value='odom'),
            DeclareLaunchArgument(
                'base_frame', default_value='', description="empty: the cloud's frame"
            ),
            DeclareLaunchArgument('rviz', default_value='false', description='start RViz'),
            OpaqueFunction(function=_register_node),
            Node(
                package='rviz2',
                executable='rviz2',
                arguments=['-d', PathJoinSubstitution([share, 'rviz', 'register.rviz'])],
                condition=IfCondition(LaunchConfiguration('rviz')),
            ),
        ]
    )
