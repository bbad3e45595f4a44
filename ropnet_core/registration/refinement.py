"""Refinement: point-to-plane ICP on the dense clouds and the rule that keeps its result.

ICP's result is kept when it explains no less of the source than its start did (or nearly as
much, ``refine.fitness_tolerance``, at a lower inlier RMSE) and stays a rotation; otherwise the
start is kept with its own quality.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ropnet_core.refine import point_to_plane_icp, point_to_plane_information
from ropnet_core.registration.rigid import RIGID_TOL, rigidity_error
from ropnet_core.registration.scoring import ScoredPair

__all__ = ['Refined', 'choose_start', 'information_at', 'other_starts', 'refine']


@dataclass(frozen=True)
class Refined:
    """An estimate after refinement.

    Attributes:
        T: (4, 4) float64 ``T_target_source`` (m).
        fitness: the source's inlier fraction on the target at ``T``.
        rmse: RMS distance of those inliers (m).
        information: (6, 6) point-to-plane information matrix at ``T`` from ICP, or None when
            ICP's result was discarded (or ICP did not run).
    """

    T: np.ndarray
    fitness: float
    rmse: float
    information: np.ndarray | None = None


def refine(pair: ScoredPair, T: np.ndarray, max_corr_voxels: float | None = None) -> Refined:
    """Point-to-plane ICP from ``T`` (4, 4) on the dense clouds.

    Args:
        pair: the pair.
        T: the start.
        max_corr_voxels: the coarse gate in voxels; None = ``refine.max_corr_voxels``.

    Returns:
        ICP's result, or ``T`` itself with its quality and no information matrix when ICP slid
        into a minimum that explains less of the source or left the rotations.
    """
    cfg = pair.config.refine
    source, target = pair.source, pair.target
    gate = cfg.max_corr_voxels if max_corr_voxels is None else max_corr_voxels
    icp = point_to_plane_icp(
        pair.icp_source,
        target.points,
        target.normals,
        T,
        max_corr_dist=gate * pair.voxel_m,
        final_corr_dist=cfg.final_corr_voxels * pair.voxel_m,
        fitness_dist=pair.fitness_dist_m,
        max_iters=cfg.max_iters,
        target_tree=target.tree,
        source_normals=source.normals[pair.icp_subset] if cfg.objective == 'symmetric' else None,
        step_damping=cfg.step_damping,
    )
    explains_as_much = icp.fitness >= icp.initial_fitness or (
        icp.fitness >= icp.initial_fitness - cfg.fitness_tolerance
        and icp.inlier_rmse < icp.initial_rmse
    )
    if explains_as_much and rigidity_error(icp.T_target_source) < RIGID_TOL:
        return Refined(icp.T_target_source, icp.fitness, icp.inlier_rmse, icp.information)
    return Refined(T, icp.initial_fitness, icp.initial_rmse)


def information_at(pair: ScoredPair, T: np.ndarray) -> np.ndarray:
    """(6, 6) point-to-plane information matrix at ``T`` with the final ICP gate."""
    return point_to_plane_information(
        pair.icp_source,
        pair.target.points,
        pair.target.normals,
        T,
        max_corr_dist=pair.config.refine.final_corr_voxels * pair.voxel_m,
        target_tree=pair.target.tree,
    )


def choose_start(
    pair: ScoredPair, T_network: np.ndarray | None, initial: np.ndarray | None
) -> tuple[np.ndarray, str, str]:
    """Where the refinement starts: the network's estimate, or the caller's ``initial`` when
    more of the source lands on the target from it (fitness, then the lower inlier RMSE).

    Returns:
        ``(T (4, 4), 'network' or 'initial', why)``; at least one of the two must be given.
    """
    if initial is None:
        return T_network, 'network', 'no initial guess'
    if T_network is None:
        return initial, 'initial', 'the network estimate is not rigid'
    network_fit = pair.quality(T_network)
    initial_fit = pair.quality(initial)
    why = f'fitness initial {initial_fit[0]:.3f} vs network {network_fit[0]:.3f}'
    if (initial_fit[0], -initial_fit[1]) > (network_fit[0], -network_fit[1]):
        return initial, 'initial', why
    return T_network, 'network', why


def other_starts(
    T_start: np.ndarray, T_network: np.ndarray | None, initial: np.ndarray | None
) -> list[tuple[str, np.ndarray]]:
    """The starts :func:`choose_start` passed over, each distinct from ``T_start``: the
    network's estimate or the caller's ``initial`` (whichever was not chosen) and the identity.

    Returns:
        ``[(name, T (4, 4)), ...]``, names 'network', 'initial', 'identity'; a start within
        1e-6 (max abs entry) of ``T_start`` or of one listed before it is left out.
    """
    starts: list[tuple[str, np.ndarray]] = []
    for name, T in (('network', T_network), ('initial', initial), ('identity', np.eye(4))):
        if T is None:
            continue
        if all(np.abs(T - other).max() > 1e-6 for other in [T_start, *(t for _, t in starts)]):
            starts.append((name, T))
    return starts
