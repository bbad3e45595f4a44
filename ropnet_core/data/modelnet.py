"""The ``modelnet40_ply_hdf5_2048`` layout: reading the paper's splits, and writing the layout.

A dataset folder holds

- ``ply_data_train{k}.h5`` / ``ply_data_test{k}.h5`` shards, each with ``data`` (N, P, 3) float32
  points, ``normal`` (N, P, 3) float32 unit normals and ``label`` (N, 1) integer category indices;
- ``train_files.txt`` / ``test_files.txt`` listing the shards (entries may carry a folder prefix
  such as ``data/modelnet40_ply_hdf5_2048/``; they are resolved by base name);
- ``shape_names.txt``: one category name per line, line ``i`` naming label ``i``;
- optionally ``symmetric_names.txt`` (categories excluded from AO; default: ModelNet40's eight
  symmetric categories) and ``held_out_names.txt`` (the unseen-category test set; default: the
  second half of ``shape_names.txt``, which for ModelNet40 is the paper's last 20 categories).

Splits (paper, Sec. 4): unseen shapes use every category (``categories='all'``); unseen categories
train on ``'unseen_train'`` and test on ``'unseen_test'``; ``symmetric='AO'`` drops the symmetric
categories, ``'TO'`` keeps all objects.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ropnet_core.errors import DatasetError, InputError

__all__ = [
    'MODELNET40_SYMMETRIC',
    'ShapeSet',
    'load_split',
    'read_names',
    'write_split',
]

MODELNET40_SYMMETRIC = (
    'bottle',
    'bowl',
    'cone',
    'cup',
    'flower_pot',
    'lamp',
    'tent',
    'vase',
)
"""Symmetric ModelNet40 categories (RPMNet, OMNet), removed from the AO evaluation."""

PARTITIONS = ('train', 'test')
CATEGORY_SPLITS = ('all', 'unseen_train', 'unseen_test')
SYMMETRY_SPLITS = ('TO', 'AO')
SHAPE_NAMES_FILE = 'shape_names.txt'
SYMMETRIC_NAMES_FILE = 'symmetric_names.txt'
HELD_OUT_NAMES_FILE = 'held_out_names.txt'


@dataclass
class ShapeSet:
    """Shapes of one split, with their normals and categories.

    Attributes:
        points: (S, P, 3) float32 xyz, P = 2048 in ModelNet40.
        normals: (S, P, 3) float32 unit normals.
        labels: (S,) int64 category index into ``names``.
        names: all category names of the dataset (``shape_names.txt``), not only those present.
        symmetric_mask: (S,) bool, True for shapes of a symmetric category.
    """

    points: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    names: list[str]
    symmetric_mask: np.ndarray

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def subset(self, mask: np.ndarray) -> ShapeSet:
        """The shapes where ``mask`` (S,) bool (or an index array) selects them."""
        return ShapeSet(
            points=self.points[mask],
            normals=self.normals[mask],
            labels=self.labels[mask],
            names=list(self.names),
            symmetric_mask=self.symmetric_mask[mask],
        )


def read_names(path: Path) -> list[str]:
    """Non-empty, stripped lines of a names file; :class:`DatasetError` when it is missing."""
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise DatasetError(f'{path}: cannot read names file: {err}') from err
    return [line.strip() for line in lines if line.strip()]


def _check_choice(name: str, value: str, choices: Sequence[str]) -> None:
    if value not in choices:
        raise InputError(f'{name} must be one of {list(choices)}, got {value!r}')


def _optional_names(root: Path, file_name: str, shape_names: list[str]) -> list[str] | None:
    """Names listed in an optional file beside ``shape_names.txt``; all must be categories."""
    path = root / file_name
    if not path.exists():
        return None
    names = read_names(path)
    unknown = sorted(set(names) - set(shape_names))
    if unknown:
        raise DatasetError(f'{path}: names not in {SHAPE_NAMES_FILE}: {unknown}')
    return names


def _shard_paths(root: Path, partition: str) -> list[Path]:
    """Shard files of a partition, from ``{partition}_files.txt`` or, without it, by pattern."""
    list_file = root / f'{partition}_files.txt'
    if list_file.exists():
        entries = read_names(list_file)
        if not entries:
            raise DatasetError(f'{list_file}: lists no HDF5 files')
        # The official lists carry a 'data/modelnet40_ply_hdf5_2048/' prefix.
        return [root / Path(entry).name for entry in entries]
    shards = sorted(
        root.glob(f'ply_data_{partition}*.h5'),
        key=lambda p: (len(p.name), p.name),
    )
    if not shards:
        raise DatasetError(
            f'{list_file}: missing, and no ply_data_{partition}*.h5 files in {root}'
        )
    return shards


def _read_shard(path: Path, num_names: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``data`` (N, P, 3), ``normal`` (N, P, 3) and ``label`` (N,) of one shard, validated."""
    if not path.exists():
        raise DatasetError(f'{path}: HDF5 file listed for the split does not exist')
    try:
        with h5py.File(path, 'r') as h5:
            missing = [key for key in ('data', 'normal', 'label') if key not in h5]
            if missing:
                raise DatasetError(f'{path}: missing datasets {missing} (has {sorted(h5)})')
            points = np.asarray(h5['data'][()], dtype=np.float32)
            normals = np.asarray(h5['normal'][()], dtype=np.float32)
            raw_labels = np.asarray(h5['label'][()])
    except OSError as err:
        raise DatasetError(f'{path}: not a readable HDF5 file: {err}') from err
    if points.ndim != 3 or points.shape[2] != 3 or points.shape[1] == 0:
        raise DatasetError(f'{path}: data must be (N, P, 3), got {points.shape}')
    if normals.shape != points.shape:
        raise DatasetError(f'{path}: normal {normals.shape} does not match data {points.shape}')
    if raw_labels.ndim == 2 and raw_labels.shape[1] == 1:
        raw_labels = raw_labels[:, 0]
    if raw_labels.shape != (points.shape[0],):
        raise DatasetError(
            f'{path}: label must be ({points.shape[0]}, 1) or ({points.shape[0]},), '
            f'got {raw_labels.shape}'
        )
    if not np.issubdtype(raw_labels.dtype, np.integer):
        raise DatasetError(f'{path}: label must be integer, got {raw_labels.dtype}')
    labels = raw_labels.astype(np.int64)
    if labels.size and (labels.min() < 0 or labels.max() >= num_names):
        raise DatasetError(
            f'{path}: labels in [{labels.min()}, {labels.max()}] outside the '
            f'{num_names} categories of {SHAPE_NAMES_FILE}'
        )
    if not (np.isfinite(points).all() and np.isfinite(normals).all()):
        raise DatasetError(f'{path}: data or normal holds NaN or infinite values')
    return points, normals, labels


def _split_labels(root: Path, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """The (K,) int64 labels of the symmetric and the (L,) of the held-out categories.

    Either list comes from its file in ``root`` when there is one, else from the defaults:
    the ModelNet40 symmetric categories present, and the second half of ``names``.
    """
    symmetric_names = _optional_names(root, SYMMETRIC_NAMES_FILE, names)
    if symmetric_names is None:
        symmetric_names = [name for name in MODELNET40_SYMMETRIC if name in names]
    held_out = _optional_names(root, HELD_OUT_NAMES_FILE, names)
    if held_out is None:
        held_out = names[len(names) // 2 :]
    symmetric_labels = np.array([names.index(n) for n in symmetric_names], dtype=np.int64)
    held_out_labels = np.array([names.index(n) for n in held_out], dtype=np.int64)
    return symmetric_labels, held_out_labels


def _read_partition(
    root: Path, partition: str, num_names: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All shards of ``partition`` in file order: points (S, P, 3), normals (S, P, 3), labels (S,).

    Raises:
        DatasetError: a shard is missing or malformed, or the shards differ in P.
    """
    shards = [_read_shard(path, num_names) for path in _shard_paths(root, partition)]
    num_points = {shard[0].shape[1] for shard in shards}
    if len(num_points) > 1:
        raise DatasetError(f'{root}: {partition} shards differ in points per shape: {num_points}')
    points = np.concatenate([shard[0] for shard in shards])
    normals = np.concatenate([shard[1] for shard in shards])
    labels = np.concatenate([shard[2] for shard in shards])
    return points, normals, labels


def load_split(
    root: str | Path,
    partition: str,
    categories: str = 'all',
    symmetric: str = 'TO',
) -> ShapeSet:
    """Load one split of a dataset in the ModelNet40 HDF5 layout.

    Args:
        root: the folder holding the shards, the file lists and ``shape_names.txt``.
        partition: ``'train'`` or ``'test'``.
        categories: ``'all'`` (unseen shapes), ``'unseen_train'`` (categories not held out) or
            ``'unseen_test'`` (held-out categories).
        symmetric: ``'TO'`` keeps all objects, ``'AO'`` drops the symmetric categories.

    Returns:
        The selected shapes, in file order.

    Raises:
        InputError: an argument is not one of its choices.
        DatasetError: a file is missing or does not follow the layout.
    """
    _check_choice('partition', partition, PARTITIONS)
    _check_choice('categories', categories, CATEGORY_SPLITS)
    _check_choice('symmetric', symmetric, SYMMETRY_SPLITS)
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f'{root}: dataset folder does not exist')
    names = read_names(root / SHAPE_NAMES_FILE)
    if not names:
        raise DatasetError(f'{root / SHAPE_NAMES_FILE}: lists no categories')
    if len(set(names)) != len(names):
        raise DatasetError(f'{root / SHAPE_NAMES_FILE}: category names repeat')
    symmetric_labels, held_out_labels = _split_labels(root, names)
    points, normals, labels = _read_partition(root, partition, len(names))

    keep = np.ones(labels.shape, dtype=bool)
    if categories == 'unseen_train':
        keep &= ~np.isin(labels, held_out_labels)
    elif categories == 'unseen_test':
        keep &= np.isin(labels, held_out_labels)
    symmetric_mask = np.isin(labels, symmetric_labels)
    if symmetric == 'AO':
        keep &= ~symmetric_mask
    return ShapeSet(
        points=points,
        normals=normals,
        labels=labels,
        names=names,
        symmetric_mask=symmetric_mask,
    ).subset(keep)


def _checked_split(
    points: np.ndarray,
    normals: np.ndarray,
    labels: np.ndarray,
    shape_names: Sequence[str],
    shard_size: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """The arguments of :func:`write_split`, checked: float32 points and normals (S, P, 3),
    labels (S,) and the names as strings.

    Raises:
        InputError: arrays of the wrong shape or values, bad names or a shard size under 1.
    """
    points = np.asarray(points, dtype=np.float32)
    normals = np.asarray(normals, dtype=np.float32)
    labels = np.asarray(labels)
    names = [str(name) for name in shape_names]
    if points.ndim != 3 or points.shape[2] != 3 or points.shape[0] == 0:
        raise InputError(f'points must be (S, P, 3) with S > 0, got {points.shape}')
    if normals.shape != points.shape:
        raise InputError(f'normals {normals.shape} must match points {points.shape}')
    if labels.shape != (points.shape[0],) or not np.issubdtype(labels.dtype, np.integer):
        raise InputError(f'labels must be ({points.shape[0]},) integers, got {labels.shape}')
    if (
        not names
        or len(set(names)) != len(names)
        or any(not name or name != name.strip() or '\n' in name for name in names)
    ):
        raise InputError(f'shape_names must be distinct, non-empty one-line names: {names}')
    if labels.min() < 0 or labels.max() >= len(names):
        raise InputError(
            f'labels must lie in [0, {len(names)}), got [{labels.min()}, {labels.max()}]'
        )
    if not (np.isfinite(points).all() and np.isfinite(normals).all()):
        raise InputError('points and normals must be finite')
    if shard_size < 1:
        raise InputError(f'shard_size must be >= 1, got {shard_size}')
    return points, normals, labels, names


def _write_shards(
    root: Path,
    partition: str,
    points: np.ndarray,
    normals: np.ndarray,
    labels: np.ndarray,
    num_names: int,
    shard_size: int,
) -> list[Path]:
    """Write (S, P, 3) points and normals and (S,) labels as shards of ``shard_size`` shapes.

    The shards of ``partition`` beyond the new last one are removed.

    Returns:
        The shard paths written, in order.
    """
    label_dtype = np.uint8 if num_names <= 256 else np.int32
    paths = []
    for shard, start in enumerate(range(0, points.shape[0], shard_size)):
        stop = start + shard_size
        path = root / f'ply_data_{partition}{shard}.h5'
        with h5py.File(path, 'w') as h5:
            h5.create_dataset('data', data=points[start:stop])
            h5.create_dataset('normal', data=normals[start:stop])
            h5.create_dataset('label', data=labels[start:stop, None].astype(label_dtype))
        paths.append(path)
    for stale in root.glob(f'ply_data_{partition}*.h5'):
        suffix = stale.stem[len(f'ply_data_{partition}') :]
        if suffix.isdigit() and int(suffix) >= len(paths):
            stale.unlink()
    return paths


def write_split(
    root: str | Path,
    partition: str,
    points: np.ndarray,
    normals: np.ndarray,
    labels: np.ndarray,
    shape_names: Sequence[str],
    shard_size: int = 2048,
) -> list[Path]:
    """Write one partition in the ModelNet40 HDF5 layout (shards, file list, shape names).

    Shards of the partition left over from an earlier, larger write are removed. An existing
    ``shape_names.txt`` must list the same names (both partitions share it).

    Args:
        root: the dataset folder, created if missing.
        partition: ``'train'`` or ``'test'``.
        points: (S, P, 3) xyz, stored as float32.
        normals: (S, P, 3) unit normals, stored as float32.
        labels: (S,) integer category indices into ``shape_names``.
        shape_names: category names; line ``i`` of ``shape_names.txt`` names label ``i``.
        shard_size: shapes per ``ply_data_{partition}{k}.h5`` file (2048 in ModelNet40).

    Returns:
        The shard paths written, in order.

    Raises:
        InputError: arrays of the wrong shape or values, bad names or arguments.
        DatasetError: ``shape_names.txt`` already exists with other names.
    """
    _check_choice('partition', partition, PARTITIONS)
    points, normals, labels, names = _checked_split(
        points, normals, labels, shape_names, shard_size
    )

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    names_path = root / SHAPE_NAMES_FILE
    if names_path.exists() and read_names(names_path) != names:
        raise DatasetError(f'{names_path}: exists with other category names than {names}')
    names_path.write_text(''.join(f'{name}\n' for name in names))
    paths = _write_shards(root, partition, points, normals, labels, len(names), shard_size)
    (root / f'{partition}_files.txt').write_text(''.join(f'{p.name}\n' for p in paths))
    return paths
