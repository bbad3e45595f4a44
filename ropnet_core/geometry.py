"""Batched torch geometry: rotations, rigid transforms, Kabsch, sampling, neighbours, features.

Every function takes tensors with a leading batch dimension ``B`` and works on any device and
floating dtype (results are created with ``x.device``/``x.dtype``). Transforms follow the package
convention: ``T_target_source`` maps source points into the target frame, ``p_t = R @ p_s + t``.
Quaternions are ``(x, y, z, w)`` like scipy; Euler angles are in degrees and follow scipy's
sequence names (lower case extrinsic, upper case intrinsic).

This module gathers them from :mod:`ropnet_core.rotations`, :mod:`ropnet_core.transforms`,
:mod:`ropnet_core.neighbours`, :mod:`ropnet_core.point_features` and
:mod:`ropnet_core.shape_checks`.
"""

from __future__ import annotations

from ropnet_core.neighbours import (
    ball_query,
    ball_query_from_knn,
    farthest_point_sample,
    gather_points,
    knn,
)
from ropnet_core.point_features import chamfer_distance, estimate_normals, point_pair_features
from ropnet_core.rotations import (
    euler_to_rotmat,
    quat_to_rotmat,
    rotmat_to_euler,
    rotmat_to_quat,
    scale_rotation,
)
from ropnet_core.shape_checks import check_shapes
from ropnet_core.transforms import (
    se3_compose,
    se3_from_rt,
    se3_inverse,
    transform_normals,
    transform_points,
    weighted_kabsch,
)

__all__ = [
    'ball_query',
    'ball_query_from_knn',
    'chamfer_distance',
    'check_shapes',
    'estimate_normals',
    'euler_to_rotmat',
    'farthest_point_sample',
    'gather_points',
    'knn',
    'point_pair_features',
    'quat_to_rotmat',
    'rotmat_to_euler',
    'rotmat_to_quat',
    'scale_rotation',
    'se3_compose',
    'se3_from_rt',
    'se3_inverse',
    'transform_normals',
    'transform_points',
    'weighted_kabsch',
]
