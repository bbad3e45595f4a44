"""ROPNet: partial-to-partial point cloud registration with representative overlapping points.

The ROS-free core: network, geometry, data, training, evaluation and the scan ``Registrar``.
"""

from __future__ import annotations

__version__ = '0.1.0'
