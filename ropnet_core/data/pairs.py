"""Registration pairs: the protocol, the torch dataset, pairs NPZ files and their CLI.

One import path for the pieces, each in its own module:

- :mod:`ropnet_core.data.pair_protocol`: RPMNet's partial-to-partial pair protocol (paper
  Sec. 4.3), :func:`make_pair`, with the crop and view partiality of
  :mod:`ropnet_core.data.partiality`;
- :mod:`ropnet_core.data.pair_dataset`: :class:`PairDataset`, a shape set through the protocol;
- :mod:`ropnet_core.data.pairs_file`: :class:`PairsFile`, :func:`save_pairs`,
  :func:`load_pairs`, :func:`pairs_in_random_frames`;
- :mod:`ropnet_core.data.make_pairs`: the ``ropnet-make-pairs`` command line (:func:`main`).
"""

from __future__ import annotations

import sys

from ropnet_core.data.make_pairs import main
from ropnet_core.data.pair_dataset import PairDataset
from ropnet_core.data.pair_protocol import PARTIALITIES, Pair, make_pair, overlap_labels
from ropnet_core.data.pairs_file import PairsFile, load_pairs, pairs_in_random_frames, save_pairs
from ropnet_core.data.partiality import crop_count, hidden_point_removal, visible_points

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

if __name__ == '__main__':
    sys.exit(main())
