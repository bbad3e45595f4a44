"""Preparation stage: one cloud -> :class:`PreparedCloud` (wraps :func:`prepare_cloud`)."""

from __future__ import annotations

import numpy as np

from ropnet_core.preprocess import PreparedCloud, prepare_cloud
from ropnet_core.registration.config import PreparationConfig

__all__ = ['PreparedCloud', 'prepare']


def prepare(cloud: np.ndarray, config: PreparationConfig, seed: int) -> PreparedCloud:
    """Clean, crop, voxelise, estimate normals and draw the network sample of one frame.

    Args:
        cloud: (N, 3) xyz or (N, 6) xyz + unit normals (m), in the sensor frame.
        config: the preparation section.
        seed: seed of the random sampling.

    Returns:
        The prepared cloud, reusable as the source of one pair and the target of the next.

    Raises:
        InputError: wrong shape (e.g. (N, 4)) or dtype, or too few usable points (empty,
            all NaN, out of range, coincident or collinear).
    """
    return prepare_cloud(
        cloud,
        num_points=config.num_points,
        sampling=config.sampling,
        voxel_size_m=config.voxel_size_m,
        voxel_auto_fraction=config.voxel_auto_fraction,
        max_dense_points=config.max_dense_points,
        min_range_m=config.min_range_m,
        max_range_m=config.max_range_m,
        normal_neighbors=config.normal_neighbors,
        orient_normals=config.orient_normals,
        min_points=config.min_points,
        seed=seed,
    )
