"""ROS 2 adapters of ropnet_core: the ``register_node`` node, bag replay and simulation."""

from __future__ import annotations

__version__ = '0.1.0'
