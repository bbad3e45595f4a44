"""``register_node``'s parameters as ROS sees them: descriptors, declaring and validating.

The schema is :data:`ropnet_ros.params.PARAMETERS` (ROS-free); this module turns it into the
node's ``rcl_interfaces`` descriptors and checks a set of new values, and gives the ``--help``
that lists it. It imports rclpy, like :mod:`ropnet_ros.register_node`.
"""

from __future__ import annotations

import argparse
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
)
from rclpy.parameter import Parameter

from ropnet_ros.errors import ParameterError
from ropnet_ros.params import PARAMETERS, NodeSettings, ParameterSpec

__all__ = ['build_parser', 'declare_parameters', 'descriptor', 'validate_parameters']


def descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """The ``rcl_interfaces/ParameterDescriptor`` of one parameter of the schema: type,
    description, read-only, range and choices."""
    kinds = {
        bool: ParameterType.PARAMETER_BOOL,
        int: ParameterType.PARAMETER_INTEGER,
        float: ParameterType.PARAMETER_DOUBLE,
        str: ParameterType.PARAMETER_STRING,
    }
    descriptor = ParameterDescriptor(
        name=spec.name,
        type=kinds[type(spec.default)],
        description=spec.description,
        read_only=spec.read_only,
    )
    low, high = spec.min_value, spec.max_value
    if low is not None and high is not None:
        if isinstance(spec.default, float):
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)
            ]
        elif isinstance(spec.default, int):
            descriptor.integer_range = [
                IntegerRange(from_value=int(low), to_value=int(high), step=0)
            ]
    if spec.choices:
        descriptor.additional_constraints = f'one of {list(spec.choices)}'
    return descriptor


def declare_parameters(node: Any) -> NodeSettings:
    """Declare every parameter of the schema on ``node`` (an ``rclpy.node.Node``).

    Returns:
        The validated settings from the declared values (overrides included).

    Raises:
        ParameterError: an override has the wrong type or value.
    """
    values = {}
    for spec in PARAMETERS:
        try:
            values[spec.name] = node.declare_parameter(
                spec.name, spec.default, descriptor(spec)
            ).value
        except (InvalidParameterTypeException, InvalidParameterValueException) as err:
            raise ParameterError(f'parameter {spec.name}: {err}') from err
    return NodeSettings.from_values(values)


def validate_parameters(
    settings: NodeSettings, parameters: list[Parameter]
) -> SetParametersResult:
    """Whether ``parameters`` set on top of ``settings`` give valid settings (with the reason)."""
    values = dict(settings.values)
    values.update({p.name: p.value for p in parameters})
    try:
        NodeSettings.from_values(values)
    except ParameterError as err:
        return SetParametersResult(successful=False, reason=str(err))
    return SetParametersResult(successful=True)


def build_parser(prog: str) -> argparse.ArgumentParser:
    """The node's command line: ``--help`` lists the parameters of the schema."""
    lines = [
        f'  {spec.name} (default {spec.default!r}{", read-only" if spec.read_only else ""}):'
        f' {spec.description}'
        for spec in PARAMETERS
    ]
    return argparse.ArgumentParser(
        prog=prog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description='Frame-to-frame ROPNet registration of a sensor_msgs/PointCloud2 stream: '
        'subscribes to points, publishes ~/relative_transform, ~/odometry, ~/path, '
        '~/overlap_cloud, /diagnostics and TF; service ~/reset.',
        epilog='ROS arguments follow --ros-args, e.g.\n'
        '  ros2 run ropnet_ros register_node --ros-args -r points:=/velodyne_points '
        '-p registration.voxel_size_m:=0.3\n\nparameters:\n' + '\n'.join(lines),
    )
