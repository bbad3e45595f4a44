"""Per-point overlap scores of a registration: the network's, sharpened by the alignment.

The network scores each source point's chance of lying in the overlap before the pair is
aligned. Once the Registrar has a valid transform, the alignment itself is evidence: a source
point with a target point within the inlier distance after alignment is very likely in the
overlap, one far from every target point is not. :func:`aligned_overlap` turns the distance of
every dense source point to the target into a Gaussian score and mixes it with the network's,
``w * exp(-d^2 / (2 sigma^2)) + (1 - w) * network`` with ``w = overlap.aligned_weight`` and
``sigma = overlap.distance_voxels`` voxels; an invalid registration keeps the network's scores,
since its alignment is not evidence. ``benchmarks/bench_overlap.py`` measures each score's ROC
AUC against the true overlap and is how the defaults were chosen (tuning pairs only).
"""

from __future__ import annotations

import numpy as np

from ropnet_core.preprocess import query_workers
from ropnet_core.registration.scoring import ScoredPair

__all__ = ['aligned_distance', 'aligned_overlap']


def aligned_distance(pair: ScoredPair, T: np.ndarray) -> np.ndarray:
    """(D,) distance (m) of every dense source point moved by ``T`` (4, 4) to the nearest
    dense target point."""
    moved = pair.source.points @ T[:3, :3].T + T[:3, 3]
    distance, _ = pair.target.tree.query(moved, k=1, workers=query_workers(moved.shape[0]))
    return np.asarray(distance, dtype=np.float64)


def aligned_overlap(
    pair: ScoredPair, T: np.ndarray, network_scores: np.ndarray, valid: bool
) -> np.ndarray:
    """The overlap score of every input source point (see the module docstring).

    Args:
        pair: the prepared pair.
        T: (4, 4) the registration's ``T_target_source`` (m).
        network_scores: (N_input,) float32 the network's scores of the input source points.
        valid: whether the registration is valid; if not, ``network_scores`` is returned.

    Returns:
        (N_input,) float32 in [0, 1]; 0 for input points dropped by preprocessing.
    """
    cfg = pair.config.overlap
    if not valid or cfg.aligned_weight <= 0.0:
        return network_scores
    sigma = max(cfg.distance_voxels * pair.voxel_m, 1e-12)
    distance = aligned_distance(pair, T)
    geometric = np.exp(-0.5 * (distance / sigma) ** 2)
    source = pair.source
    kept = source.input_to_dense >= 0
    mixed = np.zeros(source.num_input, dtype=np.float64)
    mixed[kept] = cfg.aligned_weight * geometric[source.input_to_dense[kept]] + (
        1.0 - cfg.aligned_weight
    ) * network_scores[kept].astype(np.float64)
    return np.clip(mixed, 0.0, 1.0).astype(np.float32)
