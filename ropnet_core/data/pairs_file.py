"""Fixed registration pairs in NPZ files, and those pairs moved into random world frames.

Pairs files (NPZ): ``src`` (P, N, 3) and ``tgt`` (P, M, 3) float, required; ``T_gt`` (P, 4, 4),
``src_normals``, ``tgt_normals``, ``overlap_src`` (P, N) bool and ``overlap_tgt`` (P, M) bool,
optional. Readers ignore other keys (names, metadata), so files from other tools load.
"""

from __future__ import annotations

import dataclasses
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ropnet_core.atomic import atomic_open
from ropnet_core.errors import DatasetError, InputError, RopnetError
from ropnet_core.frames import pair_in_frame, random_frame

__all__ = ['PairsFile', 'load_pairs', 'pairs_in_random_frames', 'save_pairs']

_FRAME_STREAM = 2
"""Seed stream of the frames (0 and 1 are the pair dataset's test and training streams)."""
_FLOAT_KEYS = ('src', 'tgt', 'T_gt', 'src_normals', 'tgt_normals')
_LABEL_KEYS = ('overlap_src', 'overlap_tgt')
_PAIRS_KEYS = _FLOAT_KEYS + _LABEL_KEYS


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
