"""Error classes of ``ropnet_ros``; only entry points turn them into exit codes."""

from __future__ import annotations

from ropnet_core.errors import InputError, RopnetError

__all__ = [
    'ParameterError',
    'PointCloud2Error',
    'RopnetRosError',
]


class RopnetRosError(RopnetError):
    """Base class of every error raised on purpose by ``ropnet_ros``."""


class PointCloud2Error(RopnetRosError, InputError):
    """A ``sensor_msgs/PointCloud2`` message (or an array meant for one) is malformed.

    Subclasses :class:`ValueError` through :class:`ropnet_core.errors.InputError`.
    """


class ParameterError(RopnetRosError, InputError):
    """A node parameter has a value outside its declared type or range."""
