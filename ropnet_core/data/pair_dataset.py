"""The torch dataset of registration pairs: a shape set through the pair protocol.

Test pairs are a function of (seed, index); training pairs of (seed, epoch, index).
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from ropnet_core.config import PairConfig
from ropnet_core.data.modelnet import (
    ShapeSet,
)
from ropnet_core.data.pair_protocol import Pair, check_pair_config, make_pair
from ropnet_core.errors import InputError

__all__ = ['PairDataset']

_TEST_STREAM, _TRAIN_STREAM = 0, 1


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
        check_pair_config(config)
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
