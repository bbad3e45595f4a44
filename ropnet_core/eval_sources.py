"""The pairs ``ropnet-eval`` scores: a pairs file, a dataset split, each in the paper's protocol
or the random-frame one, as batches plus what the table header and the figures need."""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from ropnet_core import geometry
from ropnet_core.config import PairConfig
from ropnet_core.data.modelnet import load_split
from ropnet_core.data.pairs import PairDataset, load_pairs, overlap_labels, pairs_in_random_frames
from ropnet_core.data.procedural import ensure_dataset
from ropnet_core.errors import InputError
from ropnet_core.inference import iterate_in_batches

__all__ = ['PairSource', 'pair_source', 'pairs_file_source', 'split_dataset', 'split_source']


@dataclasses.dataclass(frozen=True)
class PairSource:
    """Batches of pairs plus a one-line description for the table header, the clouds of pair i
    ((N, 6) source, (M, 6) target, for figures) and, for a dataset split, each pair's category
    name (input order) and the names of the symmetric ones."""

    batches: Iterable[Mapping[str, Any]]
    first_batch: Mapping[str, Any]
    description: str
    clouds: Callable[[int], tuple[np.ndarray, np.ndarray]]
    categories: list[str] | None = None
    symmetric: frozenset[str] = frozenset()


def _with_normals(points: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    """(P, N, 3) points and normals -> (P, N, 6); missing normals are estimated (PCA, k = 16)."""
    if normals is None:
        chunks = [
            geometry.estimate_normals(torch.from_numpy(points[i : i + 64])).numpy()
            for i in range(0, len(points), 64)
        ]
        normals = np.concatenate(chunks)
    return np.concatenate([points, normals], axis=-1).astype(np.float32)


def pairs_file_source(
    path: Path, batch_size: int, frame_seed: int | None = None, frame_offset: float = 1.0
) -> PairSource:
    """The pairs of a file; with ``frame_seed``, each in its random frame (random-frame
    protocol). Files with ``T_gt`` but no overlap labels get labels computed from their clouds
    (:func:`ropnet_core.data.pairs.overlap_labels`, noise included where the clouds have it)."""
    pairs = load_pairs(path)
    if frame_seed is not None:
        pairs = pairs_in_random_frames(pairs, frame_seed, frame_offset)
    arrays: dict[str, np.ndarray] = {
        'src': _with_normals(pairs.src, pairs.src_normals),
        'tgt': _with_normals(pairs.tgt, pairs.tgt_normals),
    }
    labels = 'no overlap labels'
    if pairs.T_gt is not None:
        arrays['T_gt'] = pairs.T_gt
        if pairs.overlap_src is not None:
            arrays['overlap_src'] = pairs.overlap_src
            labels = 'overlap labels from the file'
        else:
            threshold = PairConfig().overlap_threshold
            arrays['overlap_src'] = np.stack(
                [
                    overlap_labels(pairs.src[i], pairs.tgt[i], pairs.T_gt[i], threshold)[0]
                    for i in range(len(pairs))
                ]
            )
            labels = f'overlap labels computed (d = {threshold})'
    batches = list(iterate_in_batches(arrays, batch_size))
    normals = (
        'normals from the file'
        if pairs.src_normals is not None and pairs.tgt_normals is not None
        else 'estimated normals where missing'
    )
    frames = '' if frame_seed is None else f', random frames (seed {frame_seed})'
    return PairSource(
        batches,
        batches[0],
        f'{len(pairs)} pairs from {path} ({normals}, {labels}{frames})',
        lambda i: (arrays['src'][i], arrays['tgt'][i]),
    )


def split_dataset(
    root: str | os.PathLike[str],
    partition: str = 'test',
    unseen: bool = True,
    symmetric: str = 'TO',
    noise: bool = False,
    seed: int = 0,
    num_points: int | None = None,
    random_frame: bool = False,
    frame_offset: float = PairConfig.random_frame_offset,
    partiality: str = PairConfig.partiality,
) -> PairDataset:
    """The test pairs ``ropnet-eval --data`` scores: RPMNet's protocol on a split, pair i from
    shape i mod S, each depending only on (seed, i).

    Args:
        root: dataset root in the ModelNet40 layout.
        partition: ``train`` or ``test``.
        unseen: only the held-out categories.
        symmetric: ``AO`` drops the symmetric categories, ``TO`` keeps them.
        noise: Gaussian noise on the clouds.
        seed: seed of the pairs.
        num_points: points per cloud before cropping (default the protocol's 1024).
        random_frame: the random-frame protocol: the same pairs, each in a random world frame.
        frame_offset: its offsets are U[-frame_offset, frame_offset] per axis.
        partiality: ``crop`` (the paper's), ``view`` or ``mixed``
            (:attr:`ropnet_core.config.PairConfig.partiality`).
    """
    shapes = load_split(
        root, partition, categories='unseen_test' if unseen else 'all', symmetric=symmetric
    )
    config = dataclasses.replace(
        PairConfig(),
        noise=noise,
        random_frame=random_frame,
        random_frame_offset=frame_offset,
        partiality=partiality,
    )
    if num_points is not None:
        config = dataclasses.replace(config, num_points=num_points)
    return PairDataset(shapes, config, train=False, seed=seed)


def split_source(args: argparse.Namespace, random_frame: bool) -> PairSource:
    """The pairs of the split ``args`` name (``--data``, ``--partition``, ...), the first
    ``--count`` of them, with their categories."""
    root = ensure_dataset(progress=True) if args.data is None else args.data
    categories = 'unseen_test' if args.unseen else 'all'
    dataset = split_dataset(
        root,
        args.partition,
        args.unseen,
        args.symmetric,
        args.noise,
        args.seed,
        args.num_points,
        random_frame=random_frame,
        frame_offset=args.frame_offset,
        partiality=args.partiality,
    )
    shapes = dataset.shapes
    count = len(dataset) if args.count is None else min(args.count, len(dataset))
    if count == 0:
        raise InputError(
            f'{root}: the {args.partition} split ({categories}, {args.symmetric}) holds no shapes'
        )
    loader = DataLoader(
        Subset(dataset, range(count)),
        batch_size=args.batch_size,
        shuffle=False,
        num_workers=args.workers,
        generator=torch.Generator().manual_seed(args.seed),
    )
    first = next(iter(DataLoader(Subset(dataset, [0]), batch_size=1)))
    # PairDataset draws pair i from shape i mod S.
    pair_categories = [shapes.names[int(shapes.labels[i % len(shapes)])] for i in range(count)]
    symmetric = frozenset(
        shapes.names[int(label)] for label in np.unique(shapes.labels[shapes.symmetric_mask])
    )
    description = (
        f'{count} pairs of {root} ({args.partition}, '
        f'{"unseen categories" if args.unseen else "all categories"}, '
        f'{args.symmetric}, {"noise" if args.noise else "clean"}, {args.partiality}'
        f'{", random frames" if random_frame else ""})'
    )

    def clouds(index: int) -> tuple[np.ndarray, np.ndarray]:
        pair = dataset.pair(index)
        return pair.src, pair.tgt

    return PairSource(loader, first, description, clouds, pair_categories, symmetric)


def pair_source(args: argparse.Namespace, random_frame: bool) -> PairSource:
    """The pairs of ``--pairs`` or of the split, in the protocol ``random_frame`` names."""
    if args.pairs is not None:
        frame_seed = args.seed if random_frame else None
        return pairs_file_source(args.pairs, args.batch_size, frame_seed, args.frame_offset)
    return split_source(args, random_frame)
