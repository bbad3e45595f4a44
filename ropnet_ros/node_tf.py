"""tf2 for ``register_node``, feature-detected: ``tf2_ros`` is optional (absent off a ROS
install), so each helper returns None where it cannot be imported."""

from __future__ import annotations

from typing import Any

from ropnet_ros.node_frames import TransformBroadcasterLike, TransformLookupLike

__all__ = ['make_tf_broadcaster', 'make_tf_buffer']


def make_tf_broadcaster(node: Any) -> TransformBroadcasterLike | None:
    """A ``tf2_ros.TransformBroadcaster`` on ``node``; None without ``tf2_ros``."""
    try:
        from tf2_ros import TransformBroadcaster
    except ImportError:
        return None
    return TransformBroadcaster(node)


def make_tf_buffer(node: Any) -> tuple[TransformLookupLike | None, Any]:
    """A ``tf2_ros.Buffer`` and the ``TransformListener`` that fills it from ``node``; (None,
    None) without ``tf2_ros``."""
    try:
        from tf2_ros import Buffer, TransformListener
    except ImportError:
        return None, None
    buffer = Buffer()
    return buffer, TransformListener(buffer, node)
