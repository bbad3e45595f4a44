"""Features stage: a candidate that owes nothing to the network, from matched FPFH descriptors.

FPFH descriptors of both dense clouds (cached in ``PreparedCloud.cache``), nearest descriptors
both ways (or mutual) filtered by FGR's tuple test, and Fast Global Registration
(:mod:`ropnet_core.global_registration`), once per radius and matching mode. The
``features.candidates`` estimates that explain most of the pair as they are are refined; one
wins by ``starts.margin`` (ending within ``starts.reach_deg`` of the start) or
``starts.turn_margin`` (farther, up to ``features.reach_deg``).
"""

from __future__ import annotations

import time

import numpy as np

from ropnet_core.global_registration import (
    descriptor_matches,
    fast_global_registration,
    fpfh_features,
    tuple_test,
)
from ropnet_core.preprocess import PreparedCloud
from ropnet_core.registration.candidates import Best, score_candidate
from ropnet_core.registration.config import RegistrarConfig
from ropnet_core.registration.result import CandidateTrace, StageTrace
from ropnet_core.registration.rigid import (
    RIGID_TOL,
    fixed_subset,
    project_to_rotation,
    rigidity_error,
    rotation_angle_deg,
)
from ropnet_core.registration.scoring import ScoredPair

__all__ = ['FeaturesStage', 'cloud_features', 'feature_estimates']


def cloud_features(
    cloud: PreparedCloud, radius_m: float, config: RegistrarConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """FPFH descriptors of a prepared cloud at ``radius_m``, computed once per cloud and radius
    (a sequence reuses a frame's as source and as target), on a fixed random subset of at most
    ``features.max_points`` dense points (neighbourhoods within the subset).

    Returns:
        ``(points (F, 3), features (F, 33), valid (F,) bool)``: the subset and its descriptors,
        see :func:`ropnet_core.global_registration.fpfh_features`.
    """
    cfg = config.features
    key = ('fpfh', float(radius_m), cfg.max_neighbors, cfg.max_points, config.seed)
    if key not in cloud.cache:
        subset = fixed_subset(cloud.num_dense, cfg.max_points, config.seed + 4)
        points = cloud.points[subset]
        features, valid = fpfh_features(
            points,
            cloud.normals[subset],
            radius_m,
            cfg.max_neighbors,
            cloud.tree if isinstance(subset, slice) else None,
        )
        cloud.cache[key] = (points, features, valid)
    return cloud.cache[key]


def feature_estimates(
    source: PreparedCloud, target: PreparedCloud, config: RegistrarConfig
) -> np.ndarray:
    """FGR on FPFH matches of the two clouds, once per radius of ``features.radii_voxels`` and
    matching mode of ``features.matches``.

    Returns:
        (H, 4, 4) rigid estimates of ``T_target_source``; H may be 0 (too few matches, or no
        rotation came out).
    """
    cfg = config.features
    voxel = max(source.voxel_size_m, target.voxel_size_m)
    estimates = []
    for radius_voxels in cfg.radii_voxels:
        radius = radius_voxels * voxel  # one radius for both: comparable descriptors
        source_points, source_features, source_valid = cloud_features(source, radius, config)
        target_points, target_features, target_valid = cloud_features(target, radius, config)
        nearest, mutual = descriptor_matches(
            source_features, target_features, source_valid=source_valid, target_valid=target_valid
        )
        for mode in cfg.matches:
            matches = tuple_test(
                nearest[mutual] if mode == 'mutual' else nearest,
                source_points,
                target_points,
                rng=np.random.default_rng(config.seed + 3),
            )
            if len(matches) < 3:
                continue
            T = fast_global_registration(
                source_points, target_points, matches, max_corr_dist=cfg.corr_voxels * voxel
            )
            if np.isfinite(T).all() and rigidity_error(T) <= RIGID_TOL:
                estimates.append(project_to_rotation(T))
    return np.array(estimates).reshape(-1, 4, 4)


class FeaturesStage:
    """The FGR candidates (candidate 'features'); times its search as ``features``."""

    name = 'features'

    def enabled(self, config: RegistrarConfig) -> bool:
        """``features.enabled``."""
        return config.features.enabled

    def run(self, pair: ScoredPair, best: Best, timings: dict[str, float]) -> StageTrace:
        """Where the pair still fits below ``refine.fallback_below_fitness``."""
        tick = time.perf_counter()
        cfg = pair.config
        below = cfg.refine.fallback_below_fitness
        if not cfg.features.enabled:
            return StageTrace(self.name, ran=False, note='features.enabled is False')
        if best.explained >= below:
            note = f'the pair is explained {best.explained:.3f} >= {below}'
            return StageTrace(self.name, ran=False, note=note)
        estimates = feature_estimates(pair.source, pair.target, cfg)
        found = len(estimates)
        if found > cfg.features.candidates:
            # Ranked as they are: FGR's estimates are already converged, and the coarse steps
            # of the multi-start stage would move the right ones off the truth.
            estimates = pair.best_distinct(estimates, cfg.features.candidates, 1.0)
        timings[self.name] = time.perf_counter() - tick
        traces = tuple(self._try(pair, best, T) for T in estimates)
        note = f'{found} FGR estimates, {len(estimates)} refined'
        return StageTrace(self.name, time.perf_counter() - tick, True, note, traces)

    @staticmethod
    def _try(pair: ScoredPair, best: Best, T: np.ndarray) -> CandidateTrace:
        cfg = pair.config
        scored = score_candidate(pair, T, best.T_start)
        # As for the extra starts: a near pose by the start margin, a far one by the turn margin.
        jump = rotation_angle_deg(scored.refined.T, best.T_start)
        near = jump <= cfg.starts.reach_deg
        margin = cfg.starts.margin if near else cfg.starts.turn_margin
        within = jump <= cfg.features.reach_deg
        wins = scored.score > best.score + margin and within
        note = (
            f'{jump:.1f} deg from the start; '
            f'score vs {best.candidate} {best.score:.3f} + margin {margin}'
        )
        if not within:
            note = f'{jump:.1f} deg from the start, beyond features.reach_deg'
        if wins:
            best.adopt(scored, 'features')
        return scored.trace('features', wins, note)
