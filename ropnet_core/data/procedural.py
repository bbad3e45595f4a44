"""The procedural shape families written as a dataset in the ModelNet40 HDF5 layout.

The shapes themselves are built by :mod:`ropnet_core.data.shapes` (re-exported here); this module
writes both partitions, with the held-out families only in the test partition, for the
unseen-category protocol.

Command line: ``ropnet-make-dataset --output DIR [--train-per-family N] [--test-per-family N]
[--seed S] [--overwrite]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ropnet_core.data.modelnet import (
    HELD_OUT_NAMES_FILE,
    SHAPE_NAMES_FILE,
    SYMMETRIC_NAMES_FILE,
    write_split,
)
from ropnet_core.data.shapes import (
    FAMILIES,
    HELD_OUT_FAMILIES,
    NUM_POINTS,
    Family,
    Mesh,
    build_mesh,
    family_names,
    generate_shape,
    normalise_points,
    sample_surface,
)
from ropnet_core.errors import DatasetError, InputError, RopnetError

__all__ = [
    'DEFAULT_TEST_PER_FAMILY',
    'DEFAULT_TRAIN_PER_FAMILY',
    'FAMILIES',
    'HELD_OUT_FAMILIES',
    'DatasetSummary',
    'Family',
    'Mesh',
    'build_mesh',
    'default_dataset_dir',
    'ensure_dataset',
    'family_names',
    'generate_dataset',
    'generate_shape',
    'main',
    'normalise_points',
    'sample_surface',
]

DEFAULT_TRAIN_PER_FAMILY = 256
"""20 training families x 256 = 5,120 training shapes."""
DEFAULT_TEST_PER_FAMILY = 64
"""27 families x 64 = 1,728 test shapes."""
METADATA_FILE = 'procedural.json'
GENERATOR_VERSION = 1
_PARTITION_CODES = {'train': 0, 'test': 1}


@dataclass(frozen=True)
class DatasetSummary:
    """What :func:`generate_dataset` wrote.

    Attributes:
        root: the dataset folder.
        train_shapes: shapes in the train partition.
        test_shapes: shapes in the test partition.
        families: number of families (categories).
        seconds: wall time of the generation (s).
    """

    root: Path
    train_shapes: int
    test_shapes: int
    families: int
    seconds: float


def _shape_seed(seed: int, partition: str, family: str, index: int) -> np.random.Generator:
    """Generator of one shape: stable under adding families or changing counts."""
    entropy = [seed, _PARTITION_CODES[partition], zlib.crc32(family.encode()), index]
    return np.random.default_rng(entropy)


def _generate_partition(
    partition: str, count: int, seed: int, bar: tqdm
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    names = family_names()
    families = [f for f in FAMILIES if partition == 'test' or f.name not in HELD_OUT_FAMILIES]
    total = count * len(families)
    points = np.empty((total, NUM_POINTS, 3), dtype=np.float32)
    normals = np.empty((total, NUM_POINTS, 3), dtype=np.float32)
    labels = np.empty(total, dtype=np.int64)
    row = 0
    for family in families:
        for index in range(count):
            rng = _shape_seed(seed, partition, family.name, index)
            points[row], normals[row] = generate_shape(family.name, rng)
            labels[row] = names.index(family.name)
            row += 1
            bar.update(1)
    # ModelNet40's shards mix categories.
    order = np.random.default_rng([seed, _PARTITION_CODES[partition]]).permutation(total)
    return points[order], normals[order], labels[order]


def generate_dataset(
    root: str | Path,
    train_per_family: int = DEFAULT_TRAIN_PER_FAMILY,
    test_per_family: int = DEFAULT_TEST_PER_FAMILY,
    seed: int = 0,
    progress: bool = False,
) -> DatasetSummary:
    """Generate both partitions into ``root`` in the ModelNet40 HDF5 layout.

    Held-out families get ``test_per_family`` test shapes and no training shapes. Besides the
    layout, ``symmetric_names.txt``, ``held_out_names.txt`` and ``procedural.json`` (the
    generator's parameters) are written.

    Args:
        root: dataset folder (created if missing).
        train_per_family: training shapes per non-held-out family (>= 1).
        test_per_family: test shapes per family (>= 1).
        seed: dataset seed (>= 0).
        progress: show a tqdm progress bar on stderr.

    Raises:
        InputError: a count or the seed is out of range.
    """
    if train_per_family < 1 or test_per_family < 1:
        raise InputError(
            f'shapes per family must be >= 1, got train={train_per_family}, test={test_per_family}'
        )
    if seed < 0:
        raise InputError(f'seed must be >= 0, got {seed}')
    root = Path(root)
    names = family_names()
    train_families = len(FAMILIES) - len(HELD_OUT_FAMILIES)
    total = train_per_family * train_families + test_per_family * len(FAMILIES)
    start = time.perf_counter()
    with tqdm(total=total, disable=not progress, unit='shape', desc='shapes') as bar:
        train = _generate_partition('train', train_per_family, seed, bar)
        test = _generate_partition('test', test_per_family, seed, bar)
    write_split(root, 'train', *train, names)
    write_split(root, 'test', *test, names)
    symmetric = [f.name for f in FAMILIES if f.symmetric]
    (root / SYMMETRIC_NAMES_FILE).write_text(''.join(f'{n}\n' for n in symmetric))
    (root / HELD_OUT_NAMES_FILE).write_text(''.join(f'{n}\n' for n in HELD_OUT_FAMILIES))
    seconds = time.perf_counter() - start
    metadata = {
        'generator': __name__,
        'version': GENERATOR_VERSION,
        'seed': seed,
        'train_per_family': train_per_family,
        'test_per_family': test_per_family,
        'num_points': NUM_POINTS,
        'families': names,
        'held_out': list(HELD_OUT_FAMILIES),
        'symmetric': symmetric,
        'train_shapes': len(train[2]),
        'test_shapes': len(test[2]),
        'seconds': round(seconds, 2),
    }
    (root / METADATA_FILE).write_text(json.dumps(metadata, indent=2) + '\n')
    return DatasetSummary(root, len(train[2]), len(test[2]), len(FAMILIES), seconds)


def default_dataset_dir() -> Path:
    """``$ROPNET_DATA`` if set, else ``~/.cache/ropnet/procedural``."""
    override = os.environ.get('ROPNET_DATA')
    if override:
        return Path(override).expanduser()
    return Path.home() / '.cache' / 'ropnet' / 'procedural'


def _is_complete(root: Path) -> bool:
    required = (METADATA_FILE, SHAPE_NAMES_FILE, 'train_files.txt', 'test_files.txt')
    return all((root / name).is_file() for name in required)


def ensure_dataset(
    path: str | Path | None = None,
    train_per_family: int = DEFAULT_TRAIN_PER_FAMILY,
    test_per_family: int = DEFAULT_TEST_PER_FAMILY,
    seed: int = 0,
    progress: bool = False,
) -> Path:
    """The procedural dataset at ``path`` (default :func:`default_dataset_dir`), made if missing.

    An existing complete dataset is returned as it is, whatever parameters made it. A new one is
    generated into a temporary sibling folder and renamed into place, so an interrupted run
    never leaves a half-written dataset behind.

    Raises:
        DatasetError: ``path`` exists, is not empty and is not a complete dataset.
    """
    root = Path(path) if path is not None else default_dataset_dir()
    if _is_complete(root):
        return root
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise DatasetError(
            f'{root}: exists but is not a complete procedural dataset; remove it '
            'or regenerate it with ropnet-make-dataset --overwrite'
        )
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = root.parent / f'.{root.name}.tmp-{os.getpid()}'
    try:
        generate_dataset(staging, train_per_family, test_per_family, seed, progress)
        try:
            os.replace(staging, root)
        except OSError:
            if not _is_complete(root):  # not another process that finished first
                raise
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return root


_LAYOUT_PATTERNS = (
    'ply_data_train*.h5',
    'ply_data_test*.h5',
    'train_files.txt',
    'test_files.txt',
    SHAPE_NAMES_FILE,
    SYMMETRIC_NAMES_FILE,
    HELD_OUT_NAMES_FILE,
    METADATA_FILE,
)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be >= 1, got {value}')
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='ropnet-make-dataset',
        description='Generate procedural shapes in the ModelNet40 HDF5 layout.',
    )
    parser.add_argument(
        '--output',
        type=Path,
        default=None,
        help=f'dataset folder (default: {default_dataset_dir()})',
    )
    parser.add_argument(
        '--train-per-family',
        type=_positive_int,
        default=DEFAULT_TRAIN_PER_FAMILY,
        help='training shapes per family (held-out families get none)',
    )
    parser.add_argument(
        '--test-per-family',
        type=_positive_int,
        default=DEFAULT_TEST_PER_FAMILY,
        help='test shapes per family',
    )
    parser.add_argument('--seed', type=int, default=0, help='dataset seed (>= 0)')
    parser.add_argument(
        '--overwrite',
        action='store_true',
        help='replace the dataset files in a non-empty --output',
    )
    parser.add_argument('--no-progress', action='store_true', help='hide the progress bar')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``ropnet-make-dataset``: generate the procedural dataset; returns the exit code."""
    args = _parser().parse_args(argv)
    output: Path = args.output if args.output is not None else default_dataset_dir()
    try:
        if output.exists() and not output.is_dir():
            raise DatasetError(f'{output}: exists and is not a folder')
        if output.exists() and any(output.iterdir()):
            if not args.overwrite:
                raise DatasetError(
                    f'{output}: folder is not empty (use --overwrite to replace the dataset in it)'
                )
            for pattern in _LAYOUT_PATTERNS:
                for stale in output.glob(pattern):
                    stale.unlink()
        summary = generate_dataset(
            output,
            args.train_per_family,
            args.test_per_family,
            args.seed,
            progress=not args.no_progress,
        )
    except (RopnetError, OSError) as err:
        print(f'ropnet-make-dataset: error: {err}', file=sys.stderr)
        return 2
    total = summary.train_shapes + summary.test_shapes
    print(
        f'wrote {summary.train_shapes} train + {summary.test_shapes} test shapes of '
        f'{summary.families} families to {summary.root} in {summary.seconds:.1f} s '
        f'({total / summary.seconds:.0f} shapes/s)'
    )
    return 0


if __name__ == '__main__':
    sys.exit(main())
