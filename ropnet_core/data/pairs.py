"""RPMNet's partial-to-partial pair protocol (paper Sec. 4.3), the torch dataset, pairs NPZ files.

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

Test pairs are a function of (seed, index); training pairs of (seed, epoch, index).

Command line: ``ropnet-make-pairs --dataset DIR --partition test --categories unseen_test
--symmetric TO [--noise] [--count N] [--random-frame [--frame-offset X]] [--partiality
crop|view|mixed [--view-fraction F]] --output pairs.npz``.

Pairs files (NPZ): ``src`` (P, N, 3) and ``tgt`` (P, M, 3) float, required; ``T_gt`` (P, 4, 4),
``src_normals``, ``tgt_normals``, ``overlap_src`` (P, N) bool and ``overlap_tgt`` (P, M) bool,
optional. Readers ignore other keys (names, metadata), so files from other tools load.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import ConvexHull, QhullError, cKDTree
from scipy.spatial.transform import Rotation
from torch.utils.data import Dataset

from ropnet_core.atomic import atomic_open
from ropnet_core.config import PairConfig
from ropnet_core.data.modelnet import (
    CATEGORY_SPLITS,
    PARTITIONS,
    SYMMETRY_SPLITS,
    ShapeSet,
    load_split,
)
from ropnet_core.data.procedural import default_dataset_dir
from ropnet_core.errors import DatasetError, InputError, RopnetError
from ropnet_core.frames import pair_in_frame, random_frame

__all__ = [
    'PARTIALITIES',
    'Pair',
    'PairDataset',
    'PairsFile',
    'crop_count',
    'hidden_point_removal',
    'load_pairs',
    'main',
    'make_pair',
    'overlap_labels',
    'pairs_in_random_frames',
    'save_pairs',
    'visible_points',
]

_TEST_STREAM, _TRAIN_STREAM, _FRAME_STREAM = 0, 1, 2
_VIEW_ATTEMPTS = 8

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


def crop_count(config: PairConfig) -> int:
    """Points kept by the crop: ``ceil(keep_ratio * num_points)`` (717 for the paper)."""
    return math.ceil(config.keep_ratio * config.num_points - 1e-9)


def _check_config(config: PairConfig) -> None:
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


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    """(3,) unit vector, uniform on the sphere."""
    while True:
        direction = rng.normal(size=3)
        norm = np.linalg.norm(direction)
        if norm > 1e-8:
            return direction / norm


def _sample_and_crop(
    points: np.ndarray, normals: np.ndarray, config: PairConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Random subset of ``num_points``, then the part in front of a random plane (random order)."""
    subset = rng.choice(points.shape[0], size=config.num_points, replace=False)
    projection = points[subset] @ _random_direction(rng)
    keep = crop_count(config)
    kept = np.sort(np.argpartition(-projection, keep - 1)[:keep])  # keeps the random order
    chosen = subset[kept]
    return points[chosen], normals[chosen]


def hidden_point_removal(
    points: np.ndarray, viewpoint: np.ndarray, radius_factor: float = 100.0
) -> np.ndarray:
    """The points visible from ``viewpoint``: Katz, Tal and Basri's hidden-point removal (2007).

    With the camera at the origin, every point is flipped through a sphere of radius R
    (``p -> p + 2 (R - |p|) p / |p|``); a point is visible when its image is a vertex of the
    convex hull of the images and the camera. ``R = radius_factor * max |p|``: a larger radius
    marks more points visible (fewer missed on a sparse cloud, more seen through near the
    silhouette). On the procedural shapes (2048 points, cameras at 2-3 radii) 100 keeps a median
    of about 830 points, 18 % of them with normals facing away; 10 keeps about 600 (7 %).

    Args:
        points: (N, 3) points, N >= 4, none at the viewpoint.
        viewpoint: (3,) camera position.
        radius_factor: R as a multiple of the farthest point's distance (> 1).

    Returns:
        (V,) int64 indices of the visible points, ascending.

    Raises:
        InputError: bad shapes, a point at the viewpoint, or points the hull cannot handle
            (fewer than 4, all in one plane).
    """
    points = np.asarray(points, dtype=np.float64)
    viewpoint = np.asarray(viewpoint, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 4:
        raise InputError(f'points must be (N >= 4, 3), got {points.shape}')
    if viewpoint.shape != (3,):
        raise InputError(f'viewpoint must be (3,), got {viewpoint.shape}')
    if not radius_factor > 1.0:
        raise InputError(f'radius_factor must be > 1, got {radius_factor}')
    relative = points - viewpoint
    distance = np.linalg.norm(relative, axis=1)
    if not distance.min() > 0.0:
        raise InputError('a point lies at the viewpoint')
    radius = radius_factor * distance.max()
    flipped = relative * (2.0 * radius / distance - 1.0)[:, None]
    try:
        hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    except QhullError as err:
        raise InputError(f'hidden-point removal: no convex hull of the points: {err}') from err
    vertices = hull.vertices
    return np.sort(vertices[vertices < points.shape[0]]).astype(np.int64)


def visible_points(
    points: np.ndarray,
    normals: np.ndarray | None,
    viewpoint: np.ndarray,
    radius_factor: float = 100.0,
) -> np.ndarray:
    """What a camera at ``viewpoint`` sees: :func:`hidden_point_removal`, then, with normals,
    back-face culling (points whose normal faces away from the camera are dropped).

    Hidden-point removal alone keeps some points of surfaces seen from behind near the
    silhouette (more for larger radii); a depth sensor does not see them.

    Args:
        points: (N, 3) points.
        normals: (N, 3) outward unit normals, or None (no culling).
        viewpoint: (3,) camera position.
        radius_factor: the spherical flip's radius, see :func:`hidden_point_removal`.

    Returns:
        (V,) int64 indices of the visible points, ascending.
    """
    visible = hidden_point_removal(points, viewpoint, radius_factor)
    if normals is None:
        return visible
    towards_camera = np.asarray(viewpoint, dtype=np.float64) - points[visible]
    facing = (towards_camera * np.asarray(normals, dtype=np.float64)[visible]).sum(axis=1) > 0.0
    return visible[facing]


def _view_direction_pair(
    rng: np.random.Generator, config: PairConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Two unit camera directions an angle U[view_angle_min_deg, view_angle_max_deg] apart."""
    first = _random_direction(rng)
    while True:
        axis = np.cross(first, _random_direction(rng))
        norm = np.linalg.norm(axis)
        if norm > 1e-6:
            break
    axis /= norm
    angle = np.radians(rng.uniform(config.view_angle_min_deg, config.view_angle_max_deg))
    second = np.cos(angle) * first + np.sin(angle) * np.cross(axis, first)
    return first, second


def _sample_views(
    points: np.ndarray, normals: np.ndarray, config: PairConfig, rng: np.random.Generator
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Source and target as two cameras see the shape, ``crop_count(config)`` points each.

    Cameras look at the shape's centroid from ``U[view_distance_min, view_distance_max]``
    radii away; each cloud is a random subset (random order) of the points visible from its
    camera. A pair of viewpoints where either camera sees fewer points than needed is drawn
    again, up to ``_VIEW_ATTEMPTS`` times; after that the best pair seen is kept and the
    missing points are drawn again from the visible ones (duplicates).
    """
    keep = crop_count(config)
    centre = points.mean(axis=0)
    radius = float(np.linalg.norm(points - centre, axis=1).max())
    best: list[np.ndarray] | None = None
    for _ in range(_VIEW_ATTEMPTS):
        views = []
        for direction in _view_direction_pair(rng, config):
            distance = rng.uniform(config.view_distance_min, config.view_distance_max) * radius
            viewpoint = centre + distance * direction
            cull = normals if config.view_backface_culling else None
            views.append(visible_points(points, cull, viewpoint, config.view_hpr_radius))
        if best is None or min(map(len, views)) > min(map(len, best)):
            best = views
        if min(map(len, best)) >= keep:
            break
    assert best is not None
    clouds = []
    for visible in best:
        if len(visible) >= keep:
            chosen = rng.choice(visible, size=keep, replace=False)
        else:
            extra = rng.choice(visible, size=keep - len(visible), replace=True)
            chosen = rng.permutation(np.concatenate([visible, extra]))
        clouds.append((points[chosen], normals[chosen]))
    return clouds[0], clouds[1]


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
    _check_config(config)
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

    if train and config.flip and rng.random() < 0.5:
        axis = _HORIZONTAL_AXES[rng.integers(len(_HORIZONTAL_AXES))]
        points, normals = points.copy(), normals.copy()
        points[:, axis] *= -1.0
        normals[:, axis] *= -1.0

    view = config.partiality == 'view' or (
        config.partiality == 'mixed' and rng.random() < config.view_fraction
    )
    if view:
        (src_xyz, src_normals), (tgt_xyz, tgt_normals) = _sample_views(
            points, normals, config, rng
        )
    else:
        src_xyz, src_normals = _sample_and_crop(points, normals, config, rng)
        tgt_xyz, tgt_normals = _sample_and_crop(points, normals, config, rng)
    # Both clouds are still in the target frame: this is the ground-truth alignment.
    overlap_src = _overlap(src_xyz, tgt_xyz, config.overlap_threshold)
    overlap_tgt = _overlap(tgt_xyz, src_xyz, config.overlap_threshold)

    angles_deg = rng.uniform(0.0, config.rot_max_deg, 3)
    rotation = Rotation.from_euler('xyz', angles_deg, degrees=True).as_matrix()
    translation = rng.uniform(-config.trans_max, config.trans_max, 3)
    T_gt = np.eye(4)
    T_gt[:3, :3], T_gt[:3, 3] = rotation, translation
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


class PairDataset(Dataset):
    """Pairs made on the fly from a :class:`ShapeSet`.

    Items are dicts of tensors: ``src`` (N, 6) float32, ``tgt`` (M, 6) float32, ``T_gt``
    (4, 4) float32 (maps src into tgt), ``overlap_src`` (N,) bool, ``overlap_tgt`` (M,) bool,
    ``label`` () int64 category and ``index`` () int64 item index.

    Test pairs (``train=False``) depend only on (seed, index). Training pairs depend on
    (seed, epoch, index): call :meth:`set_epoch` before each epoch. DataLoader workers copy the
    dataset when they start, so use ``persistent_workers=False`` for the epoch to reach them.

    Args:
        shapes: the shapes.
        config: the pair protocol.
        train: training pairs (flip augmentation, fresh each epoch) or test pairs.
        seed: base seed (>= 0).
        num_pairs: number of items (default: one per shape); item i uses shape i mod S.
    """

    def __init__(
        self,
        shapes: ShapeSet,
        config: PairConfig,
        train: bool,
        seed: int = 0,
        num_pairs: int | None = None,
    ) -> None:
        _check_config(config)
        if len(shapes) == 0:
            raise InputError('PairDataset needs at least one shape')
        if seed < 0:
            raise InputError(f'seed must be >= 0, got {seed}')
        if num_pairs is not None and num_pairs < 1:
            raise InputError(f'num_pairs must be >= 1, got {num_pairs}')
        self.shapes = shapes
        self.config = config
        self.train = train
        self.seed = seed
        self.num_pairs = len(shapes) if num_pairs is None else num_pairs
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the training pairs of ``epoch`` (>= 0); test pairs do not change."""
        if epoch < 0:
            raise InputError(f'epoch must be >= 0, got {epoch}')
        self.epoch = epoch

    def __len__(self) -> int:
        return self.num_pairs

    def rng(self, index: int) -> np.random.Generator:
        """The generator that makes item ``index`` (this epoch's, for training pairs)."""
        if self.train:
            return np.random.default_rng([self.seed, _TRAIN_STREAM, self.epoch, index])
        return np.random.default_rng([self.seed, _TEST_STREAM, index])

    def pair(self, index: int) -> Pair:
        """Item ``index`` as a numpy :class:`Pair`."""
        if not 0 <= index < self.num_pairs:
            raise IndexError(f'pair index {index} out of range [0, {self.num_pairs})')
        shape = index % len(self.shapes)
        return make_pair(
            self.shapes.points[shape],
            self.shapes.normals[shape],
            self.config,
            self.rng(index),
            self.train,
        )

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        pair = self.pair(int(index))
        return {
            'src': torch.from_numpy(pair.src),
            'tgt': torch.from_numpy(pair.tgt),
            'T_gt': torch.from_numpy(pair.T_gt),
            'overlap_src': torch.from_numpy(pair.overlap_src),
            'overlap_tgt': torch.from_numpy(pair.overlap_tgt),
            'label': torch.tensor(int(self.shapes.labels[index % len(self.shapes)])),
            'index': torch.tensor(int(index)),
        }


# --------------------------------------------------------------------------------------------
# Pairs files
# --------------------------------------------------------------------------------------------


@dataclass
class PairsFile:
    """Fixed registration pairs (an NPZ file).

    Attributes:
        src: (P, N, 3) float32 source points.
        tgt: (P, M, 3) float32 target points.
        T_gt: (P, 4, 4) float32 ``T_target_source`` per pair, or None.
        src_normals: (P, N, 3) float32, or None.
        tgt_normals: (P, M, 3) float32, or None.
        overlap_src: (P, N) bool ground-truth source overlap labels (noise-free), or None.
        overlap_tgt: (P, M) bool target labels, or None.
    """

    src: np.ndarray
    tgt: np.ndarray
    T_gt: np.ndarray | None = None
    src_normals: np.ndarray | None = None
    tgt_normals: np.ndarray | None = None
    overlap_src: np.ndarray | None = None
    overlap_tgt: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.src.shape[0])


_FLOAT_KEYS = ('src', 'tgt', 'T_gt', 'src_normals', 'tgt_normals')
_LABEL_KEYS = ('overlap_src', 'overlap_tgt')
_PAIRS_KEYS = _FLOAT_KEYS + _LABEL_KEYS


def _validated(
    arrays: dict[str, np.ndarray | None], where: str, error: type[RopnetError]
) -> PairsFile:
    """Check shapes, dtypes and finiteness; ``where`` names the file in the messages."""
    checked: dict[str, np.ndarray | None] = {}
    for key in _LABEL_KEYS:
        value = arrays.get(key)
        if value is not None and np.asarray(value).dtype != np.bool_:
            raise error(
                f'{where}: {key} must be a bool array, got dtype {np.asarray(value).dtype}'
            )
        checked[key] = None if value is None else np.asarray(value)
    for key in _FLOAT_KEYS:
        value = arrays.get(key)
        if value is None:
            checked[key] = None
            continue
        value = np.asarray(value)
        if not np.issubdtype(value.dtype, np.floating):
            raise error(f'{where}: {key} must be a float array, got dtype {value.dtype}')
        if not np.isfinite(value).all():
            raise error(f'{where}: {key} holds NaN or infinite values')
        checked[key] = value.astype(np.float32)
    src, tgt = checked['src'], checked['tgt']
    if src is None or tgt is None:
        raise error(f'{where}: src and tgt are required')
    if src.ndim != 3 or src.shape[2] != 3 or src.shape[0] == 0 or src.shape[1] == 0:
        raise error(f'{where}: src must be (P, N, 3) with P, N > 0, got {src.shape}')
    count = src.shape[0]
    if tgt.ndim != 3 or tgt.shape[2] != 3 or tgt.shape[0] != count or tgt.shape[1] == 0:
        raise error(f'{where}: tgt must be ({count}, M, 3) with M > 0, got {tgt.shape}')
    for key, points in (('src_normals', src), ('tgt_normals', tgt)):
        normals = checked[key]
        if normals is not None and normals.shape != points.shape:
            raise error(f'{where}: {key} must be {points.shape}, got {normals.shape}')
    for key, points in (('overlap_src', src), ('overlap_tgt', tgt)):
        labels = checked[key]
        if labels is not None and labels.shape != points.shape[:2]:
            raise error(f'{where}: {key} must be {points.shape[:2]}, got {labels.shape}')
    T_gt = checked['T_gt']
    if T_gt is not None:
        if T_gt.shape != (count, 4, 4):
            raise error(f'{where}: T_gt must be ({count}, 4, 4), got {T_gt.shape}')
        if not np.allclose(T_gt[:, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise error(f'{where}: T_gt rows 4 must be [0, 0, 0, 1]')
        rotations = T_gt[:, :3, :3].astype(np.float64)
        gram = rotations @ rotations.transpose(0, 2, 1)
        if not (
            np.allclose(gram, np.eye(3), atol=1e-4)
            and np.allclose(np.linalg.det(rotations), 1.0, atol=1e-4)
        ):
            raise error(f'{where}: T_gt rotations must be orthonormal with det +1')
    return PairsFile(**checked)


def save_pairs(
    path: str | Path,
    src: np.ndarray,
    tgt: np.ndarray,
    T_gt: np.ndarray | None = None,
    src_normals: np.ndarray | None = None,
    tgt_normals: np.ndarray | None = None,
    overlap_src: np.ndarray | None = None,
    overlap_tgt: np.ndarray | None = None,
) -> Path:
    """Write pairs to an NPZ file atomically (a temporary file beside it, then a rename).

    Args:
        path: output file; its folder must exist.
        src: (P, N, 3) source points.
        tgt: (P, M, 3) target points.
        T_gt: (P, 4, 4) rigid transforms mapping each source into its target's frame.
        src_normals: (P, N, 3) source normals.
        tgt_normals: (P, M, 3) target normals.
        overlap_src: (P, N) bool source overlap labels.
        overlap_tgt: (P, M) bool target overlap labels.

    Returns:
        ``path``.

    Raises:
        InputError: an array has the wrong shape or non-finite values (the message names
            ``path``).
        DatasetError: the file cannot be written.
    """
    path = Path(path)
    pairs = _validated(
        {
            'src': src,
            'tgt': tgt,
            'T_gt': T_gt,
            'src_normals': src_normals,
            'tgt_normals': tgt_normals,
            'overlap_src': overlap_src,
            'overlap_tgt': overlap_tgt,
        },
        str(path),
        InputError,
    )
    arrays = {key: value for key, value in dataclasses.asdict(pairs).items() if value is not None}
    try:
        with atomic_open(path) as file:
            np.savez(file, **arrays)
    except OSError as err:
        raise DatasetError(f'{path}: cannot write pairs file: {err}') from err
    return path


def load_pairs(path: str | Path) -> PairsFile:
    """Read and validate a pairs NPZ file.

    Only the keys of :class:`PairsFile` are read; others (names, metadata of the tools that
    wrote the file) are ignored, so files written elsewhere with extra arrays load as they are.

    Raises:
        DatasetError: the file is missing, not an NPZ archive, lacks ``src`` or ``tgt``, or a
            known key holds an array of the wrong shape or dtype, or non-finite values (the
            message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f'{path}: pairs file does not exist')
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise DatasetError(f'{path}: not a readable NPZ file: {err}') from err
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise DatasetError(f'{path}: holds a single array, not an NPZ archive of named arrays')
    with archive:
        try:
            arrays = {key: archive[key] for key in _PAIRS_KEYS if key in archive.files}
        except (OSError, ValueError, zipfile.BadZipFile) as err:
            raise DatasetError(f'{path}: not a readable NPZ file: {err}') from err
        missing = [key for key in ('src', 'tgt') if key not in arrays]
        if missing:
            raise DatasetError(
                f'{path}: src and tgt are required; missing {missing} (the file holds '
                f'{sorted(archive.files)})'
            )
    return _validated(arrays, str(path), DatasetError)


def pairs_in_random_frames(pairs: PairsFile, seed: int, offset_max: float = 1.0) -> PairsFile:
    """Each pair of a file in its own random world frame (the random-frame protocol).

    Pair i's frame :func:`ropnet_core.frames.random_frame` is drawn from a generator seeded by
    (``seed``, i) alone, so it does not depend on the other pairs or on how many there are.
    Both clouds and their normals move by it; ``T_gt`` is conjugated exactly
    (:func:`ropnet_core.frames.pair_in_frame`); overlap labels are unchanged.

    Args:
        pairs: the pairs, with or without ``T_gt`` and normals.
        seed: seed of the frames (>= 0).
        offset_max: each frame offset coordinate is U[-offset_max, offset_max].

    Returns:
        A new :class:`PairsFile`, float32 like the input.
    """
    if seed < 0:
        raise InputError(f'seed must be >= 0, got {seed}')
    moved: dict[str, list[np.ndarray]] = {key: [] for key in _FLOAT_KEYS}
    for i in range(len(pairs)):
        G = random_frame(np.random.default_rng([seed, _FRAME_STREAM, i]), offset_max)
        src, tgt = pairs.src[i], pairs.tgt[i]
        if pairs.src_normals is not None:
            src = np.concatenate([src, pairs.src_normals[i]], 1)
        if pairs.tgt_normals is not None:
            tgt = np.concatenate([tgt, pairs.tgt_normals[i]], 1)
        T_gt = np.eye(4) if pairs.T_gt is None else pairs.T_gt[i]
        src, tgt, T_gt = pair_in_frame(src, tgt, T_gt, G)
        moved['src'].append(src[:, :3])
        moved['tgt'].append(tgt[:, :3])
        moved['T_gt'].append(T_gt)
        moved['src_normals'].append(src[:, 3:])
        moved['tgt_normals'].append(tgt[:, 3:])
    arrays = {key: np.stack(value).astype(np.float32) for key, value in moved.items()}
    return PairsFile(
        src=arrays['src'],
        tgt=arrays['tgt'],
        T_gt=arrays['T_gt'] if pairs.T_gt is not None else None,
        src_normals=arrays['src_normals'] if pairs.src_normals is not None else None,
        tgt_normals=arrays['tgt_normals'] if pairs.tgt_normals is not None else None,
        overlap_src=pairs.overlap_src,
        overlap_tgt=pairs.overlap_tgt,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``ropnet-make-pairs``: write fixed test pairs of a dataset split; returns the exit code."""
    parser = argparse.ArgumentParser(
        prog='ropnet-make-pairs',
        description='Make fixed registration pairs (RPMNet protocol) from a dataset split.',
    )
    parser.add_argument(
        '--dataset',
        type=Path,
        default=None,
        help=f'dataset folder in the ModelNet40 HDF5 layout (default: {default_dataset_dir()})',
    )
    parser.add_argument('--partition', choices=PARTITIONS, default='test')
    parser.add_argument('--categories', choices=CATEGORY_SPLITS, default='all')
    parser.add_argument('--symmetric', choices=SYMMETRY_SPLITS, default='TO')
    parser.add_argument('--noise', action='store_true', help='add clipped Gaussian noise')
    parser.add_argument(
        '--count',
        type=int,
        default=None,
        help='number of pairs (default: one per shape; more cycle the shapes)',
    )
    parser.add_argument('--seed', type=int, default=0, help='pair seed (>= 0)')
    parser.add_argument(
        '--random-frame',
        action='store_true',
        help='put each pair in its own random world frame (drawn from the seed)',
    )
    parser.add_argument(
        '--frame-offset',
        type=float,
        default=PairConfig.random_frame_offset,
        help='with --random-frame: frame offsets U[-X, X] per axis '
        f'(default {PairConfig.random_frame_offset})',
    )
    parser.add_argument(
        '--partiality',
        choices=PARTIALITIES,
        default=PairConfig.partiality,
        help="crop: the paper's random plane; view: what a camera sees; mixed: both",
    )
    parser.add_argument(
        '--view-fraction',
        type=float,
        default=PairConfig.view_fraction,
        help=f'with --partiality mixed: share of view pairs (default {PairConfig.view_fraction})',
    )
    parser.add_argument('--output', type=Path, required=True, help='output .npz file')
    args = parser.parse_args(argv)
    try:
        if args.count is not None and args.count < 1:
            raise InputError(f'--count must be >= 1, got {args.count}')
        config = PairConfig(
            noise=args.noise,
            random_frame=args.random_frame,
            random_frame_offset=args.frame_offset,
            partiality=args.partiality,
            view_fraction=args.view_fraction,
        )
        _check_config(config)
        dataset = args.dataset if args.dataset is not None else default_dataset_dir()
        shapes = load_split(dataset, args.partition, args.categories, args.symmetric)
        if len(shapes) == 0:
            raise DatasetError(
                f'{dataset}: split {args.partition}/{args.categories}/'
                f'{args.symmetric} holds no shapes'
            )
        pairs = PairDataset(shapes, config, train=False, seed=args.seed, num_pairs=args.count)
        made = [pairs.pair(i) for i in range(len(pairs))]
        save_pairs(
            args.output,
            src=np.stack([p.src[:, :3] for p in made]),
            tgt=np.stack([p.tgt[:, :3] for p in made]),
            T_gt=np.stack([p.T_gt for p in made]),
            src_normals=np.stack([p.src[:, 3:] for p in made]),
            tgt_normals=np.stack([p.tgt[:, 3:] for p in made]),
            overlap_src=np.stack([p.overlap_src for p in made]),
            overlap_tgt=np.stack([p.overlap_tgt for p in made]),
        )
    except (RopnetError, OSError) as err:
        print(f'ropnet-make-pairs: error: {err}', file=sys.stderr)
        return 2
    extras = [args.partiality] + ['noise'] * args.noise + ['random frames'] * args.random_frame
    print(
        f'wrote {len(made)} pairs ({args.partition}/{args.categories}/{args.symmetric}, '
        f'{", ".join(extras)}) to {args.output}'
    )
    return 0


if __name__ == '__main__':
    sys.exit(main())
