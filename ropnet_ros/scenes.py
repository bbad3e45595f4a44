"""Analytic scenes, range sensors and ray casting for simulated scan sequences (ROS-free).

A :class:`Scene` is a union of analytic primitives (oriented boxes, spheres, capped cylinders,
infinite planes). :func:`cast_rays` returns, per ray, the distance to the nearest surface, so
occlusion follows from taking the nearest hit over all primitives. A sensor (:class:`DepthCamera`,
:class:`SpinningLidar`) supplies unit ray directions in its own frame and a range noise model;
:func:`scan` turns a sensor pose ``T_world_sensor`` into a noisy cloud in the sensor frame (a
global shutter: every ray at one instant). :func:`scan_sweep` is a rolling shutter: a spinning
LiDAR's columns are fired over the sweep, each from the pose of its own instant, and every point
comes with its time after the sweep's start (the ``t`` field of an Ouster driver).

Two scenarios are built (:mod:`ropnet_ros.scenarios`): ``turntable`` (objects of about a metre
seen by a depth camera that orbits them, the paper's object scale) and ``street`` (buildings,
poles, trees and parked cars swept by a 16-beam LiDAR driving a curved road, metres). Everything
is deterministic given the seed.

This module gathers them from :mod:`ropnet_ros.scene_primitives`, :mod:`ropnet_ros.ray_casting`,
:mod:`ropnet_ros.sensors` and :mod:`ropnet_ros.scenarios`.
"""

from __future__ import annotations

from ropnet_ros.ray_casting import cast_rays
from ropnet_ros.scenarios import (
    SCENARIOS,
    Scenario,
    look_at,
    make_scenario,
    street_scenario,
    turntable_scenario,
)
from ropnet_ros.scene_primitives import Box, Cylinder, Plane, Scene, Sphere
from ropnet_ros.sensors import DepthCamera, SpinningLidar, scan, scan_sweep

__all__ = [
    'SCENARIOS',
    'Box',
    'Cylinder',
    'DepthCamera',
    'Plane',
    'Scenario',
    'Scene',
    'Sphere',
    'SpinningLidar',
    'cast_rays',
    'look_at',
    'make_scenario',
    'scan',
    'scan_sweep',
    'street_scenario',
    'turntable_scenario',
]
