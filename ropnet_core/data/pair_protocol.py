"""RPMNet's partial-to-partial pair protocol (paper Sec. 4.3): one pair from one shape.

One pair from one shape (P points with normals), in this order:

1. training only, with ``config.flip``: with probability 1/2 mirror the whole shape along one
   horizontal axis (x or z; +y is up), normals too. Both clouds come from the mirrored shape,
   so the pair stays rigid.
2. "twice sample": two independent random subsets of ``num_points`` points (source, target).
3. crop each by its own random plane: a uniformly random unit direction, keeping the
   ``ceil(keep_ratio * num_points)`` points with the largest projection onto it (717 of 1024).
   With ``config.partiality = 'view'`` (not in the paper; ``'mixed'``: for a share
   ``view_fraction`` of the pairs) steps 2-3 are what two cameras see instead: cameras at
   U[view_distance_min, view_distance_max] shape radii from the centroid, their directions
   U[view_angle_min_deg, view_angle_max_deg] apart; each cloud is a random subset of the same
   size (717) of the shape's points visible from its camera (:func:`visible_points`:
   hidden-point removal and, with ``view_backface_culling``, back-face culling by the normals).
   Viewpoints where a camera sees fewer points are drawn again (up to 8 times, which favours
   views of the larger sides); after that the missing points repeat visible ones.
4. ground-truth overlap labels on the noise-free clouds, both still in the target frame: a point
   overlaps when its nearest neighbour in the other cloud is closer than ``overlap_threshold``.
5. ``T_gt`` = [R | t] with R from extrinsic xyz Euler angles, each U[0, rot_max_deg], and t
   U[-trans_max, trans_max] per axis; the source is moved by ``inv(T_gt)`` (normals by R^T),
   so ``T_gt`` maps the source into the target frame: ``tgt ~ R @ src + t``.
6. with ``config.noise`` (training and test alike): Gaussian noise N(0, noise_sigma^2) clipped to
   +-noise_clip on every coordinate of both clouds (normals are left as they are).
7. with ``config.random_frame`` (not in the paper): the pair in a random world frame ``G``
   (Haar rotation, offset), both clouds moved by ``G``, ``T_gt`` conjugated to ``G T_gt G^-1``
   (:mod:`ropnet_core.frames`); steps 1-6 draw the same numbers, so it is the same pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ropnet_core.config import PairConfig
from ropnet_core.data.partiality import sample_and_crop, sample_views
from ropnet_core.errors import InputError
from ropnet_core.frames import pair_in_frame, random_frame

__all__ = ['PARTIALITIES', 'Pair', 'check_pair_config', 'make_pair', 'overlap_labels']

PARTIALITIES = ('crop', 'view', 'mixed')
"""Values of ``PairConfig.partiality``."""
_HORIZONTAL_AXES = (0, 2)


@dataclass
class Pair:
    """One registration problem.

    Attributes:
        src: (N, 6) float32 source xyz + unit normals, in the source frame.
        tgt: (M, 6) float32 target xyz + unit normals.
        T_gt: (4, 4) float32 ``T_target_source``: maps source points into the target frame.
        overlap_src: (N,) bool, source points with a target point within the threshold.
        overlap_tgt: (M,) bool, target points with a source point within the threshold.
    """

    src: np.ndarray
    tgt: np.ndarray
    T_gt: np.ndarray
    overlap_src: np.ndarray
    overlap_tgt: np.ndarray


def check_pair_config(config: PairConfig) -> None:
    if config.num_points < 1:
        raise InputError(f'PairConfig.num_points must be >= 1, got {config.num_points}')
    if not 0.0 < config.keep_ratio <= 1.0:
        raise InputError(f'PairConfig.keep_ratio must lie in (0, 1], got {config.keep_ratio}')
    for name in (
        'rot_max_deg',
        'trans_max',
        'noise_sigma',
        'overlap_threshold',
        'random_frame_offset',
    ):
        if not getattr(config, name) >= 0.0:
            raise InputError(f'PairConfig.{name} must be >= 0, got {getattr(config, name)}')
    if config.noise and not config.noise_clip > 0.0:
        raise InputError(f'PairConfig.noise_clip must be > 0, got {config.noise_clip}')
    if config.partiality not in PARTIALITIES:
        raise InputError(
            f'PairConfig.partiality must be one of {list(PARTIALITIES)}, got {config.partiality!r}'
        )
    if config.partiality == 'crop':
        return
    if not 0.0 <= config.view_fraction <= 1.0:
        raise InputError(
            f'PairConfig.view_fraction must lie in [0, 1], got {config.view_fraction}'
        )
    if not 0.0 < config.view_distance_min <= config.view_distance_max:
        raise InputError(
            'PairConfig needs 0 < view_distance_min <= view_distance_max, got '
            f'{config.view_distance_min} and {config.view_distance_max}'
        )
    if config.view_distance_min <= 1.0:
        raise InputError(
            'PairConfig.view_distance_min must be > 1 (cameras outside the shape), got '
            f'{config.view_distance_min}'
        )
    if not 0.0 <= config.view_angle_min_deg <= config.view_angle_max_deg <= 180.0:
        raise InputError(
            'PairConfig needs 0 <= view_angle_min_deg <= view_angle_max_deg <= 180, got '
            f'{config.view_angle_min_deg} and {config.view_angle_max_deg}'
        )
    if not config.view_hpr_radius > 1.0:
        raise InputError(f'PairConfig.view_hpr_radius must be > 1, got {config.view_hpr_radius}')


def _overlap(points: np.ndarray, other: np.ndarray, threshold: float) -> np.ndarray:
    """(N,) bool: nearest neighbour in ``other`` closer than ``threshold``."""
    distance, _ = cKDTree(other).query(points, k=1, distance_upper_bound=threshold)
    return distance < threshold


def overlap_labels(
    src: np.ndarray, tgt: np.ndarray, T_gt: np.ndarray, threshold: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth overlap labels of a pair: a point overlaps when the other cloud, aligned by
    ``T_gt``, has a point closer than ``threshold`` (the protocol's labels, on these clouds).

    Args:
        src: (N, 3+) source cloud (xyz first).
        tgt: (M, 3+) target cloud.
        T_gt: (4, 4) ``T_target_source``.
        threshold: neighbour distance (unit of the points).

    Returns:
        ``(overlap_src, overlap_tgt)``, (N,) and (M,) bool.
    """
    T_gt = np.asarray(T_gt, dtype=np.float64)
    src_in_tgt = np.asarray(src, dtype=np.float64)[:, :3] @ T_gt[:3, :3].T + T_gt[:3, 3]
    tgt_xyz = np.asarray(tgt, dtype=np.float64)[:, :3]
    return _overlap(src_in_tgt, tgt_xyz, threshold), _overlap(tgt_xyz, src_in_tgt, threshold)


def _noise(shape: tuple[int, ...], config: PairConfig, rng: np.random.Generator) -> np.ndarray:
    return np.clip(
        rng.normal(0.0, config.noise_sigma, shape), -config.noise_clip, config.noise_clip
    )


def _checked_shape(
    points: np.ndarray, normals: np.ndarray, config: PairConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) float64 points and normals, checked against the config (InputError if not)."""
    check_pair_config(config)
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f'points must be (P, 3), got {points.shape}')
    if normals.shape != points.shape:
        raise InputError(f'normals {normals.shape} must match points {points.shape}')
    if points.shape[0] < config.num_points:
        raise InputError(
            f'shape has {points.shape[0]} points, fewer than num_points = {config.num_points}'
        )
    if not (np.isfinite(points).all() and np.isfinite(normals).all()):
        raise InputError('points and normals must be finite')
    return points, normals


def _mirrored(
    points: np.ndarray, normals: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The shape mirrored along a random horizontal axis (x or z), normals too."""
    axis = _HORIZONTAL_AXES[rng.integers(len(_HORIZONTAL_AXES))]
    points, normals = points.copy(), normals.copy()
    points[:, axis] *= -1.0
    normals[:, axis] *= -1.0
    return points, normals


def _partial_clouds(
    points: np.ndarray, normals: np.ndarray, config: PairConfig, rng: np.random.Generator
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Source and target (xyz, normals), each (K, 3), by crop or by view (steps 2-3)."""
    view = config.partiality == 'view' or (
        config.partiality == 'mixed' and rng.random() < config.view_fraction
    )
    if view:
        return sample_views(points, normals, config, rng)
    source = sample_and_crop(points, normals, config, rng)
    target = sample_and_crop(points, normals, config, rng)
    return source, target


def _random_motion(
    config: PairConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """R (3, 3) from extrinsic xyz Euler angles U[0, rot_max_deg], t (3,), and T_gt (4, 4)."""
    angles_deg = rng.uniform(0.0, config.rot_max_deg, 3)
    rotation = Rotation.from_euler('xyz', angles_deg, degrees=True).as_matrix()
    translation = rng.uniform(-config.trans_max, config.trans_max, 3)
    T_gt = np.eye(4)
    T_gt[:3, :3], T_gt[:3, 3] = rotation, translation
    return rotation, translation, T_gt


def make_pair(
    points: np.ndarray,
    normals: np.ndarray,
    config: PairConfig,
    rng: np.random.Generator,
    train: bool,
) -> Pair:
    """One source/target pair from one shape, by the protocol of this module's docstring.

    Args:
        points: (P, 3) shape points, P >= ``config.num_points``.
        normals: (P, 3) unit normals.
        config: the protocol's parameters.
        rng: the only source of randomness.
        train: apply the training-only flip augmentation (when ``config.flip``).

    Returns:
        The pair; N = M = ``crop_count(config)``.

    Raises:
        InputError: arrays of the wrong shape, non-finite values, or a bad config.
    """
    points, normals = _checked_shape(points, normals, config)
    if train and config.flip and rng.random() < 0.5:
        points, normals = _mirrored(points, normals, rng)
    (src_xyz, src_normals), (tgt_xyz, tgt_normals) = _partial_clouds(points, normals, config, rng)
    # Both clouds are still in the target frame: this is the ground-truth alignment.
    overlap_src = _overlap(src_xyz, tgt_xyz, config.overlap_threshold)
    overlap_tgt = _overlap(tgt_xyz, src_xyz, config.overlap_threshold)

    rotation, translation, T_gt = _random_motion(config, rng)
    # Row vectors: (R^T (p - t))^T = (p - t)^T R.
    src_xyz = (src_xyz - translation) @ rotation
    src_normals = src_normals @ rotation

    if config.noise:
        src_xyz = src_xyz + _noise(src_xyz.shape, config, rng)
        tgt_xyz = tgt_xyz + _noise(tgt_xyz.shape, config, rng)
    src = np.concatenate([src_xyz, src_normals], 1)
    tgt = np.concatenate([tgt_xyz, tgt_normals], 1)
    if config.random_frame:
        # Drawn last, so the pair is the paper protocol's pair put in a world frame.
        src, tgt, T_gt = pair_in_frame(
            src, tgt, T_gt, random_frame(rng, config.random_frame_offset)
        )
    return Pair(
        src=src.astype(np.float32),
        tgt=tgt.astype(np.float32),
        T_gt=T_gt.astype(np.float32),
        overlap_src=overlap_src,
        overlap_tgt=overlap_tgt,
    )
