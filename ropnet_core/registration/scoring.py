"""How estimates of one pair are scored: pair fitness, reverse fitness, drift, best distinct.

A candidate is judged on how much of the PAIR it explains: the mean of the source's fitness on
the target and the target's on the source (a wrong pose on a shape with near-symmetries can
cover one side well), less its drift from where it started (the network's estimate is a prior).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ropnet_core.preprocess import PreparedCloud, query_workers
from ropnet_core.refine import alignment_quality
from ropnet_core.registration.config import RegistrarConfig
from ropnet_core.registration.rigid import fixed_subset, rotation_angle_deg

__all__ = ['ScoredPair']


@dataclass(frozen=True)
class ScoredPair:
    """One prepared pair with the fixed subsets and distances every stage scores it with.

    Attributes:
        source: the cloud to move.
        target: the reference cloud.
        config: the registrar's configuration.
        voxel_m: the coarser of the two dense clouds' voxels (m); distances in voxels use it.
        icp_subset: fixed random subset of the dense source used by ICP and the fitness
            (``refine.max_points``).
    """

    source: PreparedCloud
    target: PreparedCloud
    config: RegistrarConfig
    voxel_m: float
    icp_subset: np.ndarray | slice

    @classmethod
    def of(
        cls, source: PreparedCloud, target: PreparedCloud, config: RegistrarConfig
    ) -> ScoredPair:
        """The pair with its voxel and ICP subset."""
        subset = fixed_subset(source.num_dense, config.refine.max_points, config.seed)
        return cls(source, target, config, max(source.voxel_size_m, target.voxel_size_m), subset)

    @cached_property
    def icp_source(self) -> np.ndarray:
        """(S, 3) the ICP subset of the dense source (m)."""
        return self.source.points[self.icp_subset]

    @cached_property
    def extent_m(self) -> float:
        """The dense target's extent (m): the diagonal of its bounding box."""
        points = self.target.points
        if not len(points):
            return 0.0
        return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))

    @property
    def fitness_dist_m(self) -> float:
        """Inlier distance (m): ``refine.fitness_distance_voxels`` voxels."""
        return self.config.refine.fitness_distance_voxels * self.voxel_m

    def quality(self, T: np.ndarray) -> tuple[float, float]:
        """``(fitness, inlier RMSE (m))`` of the ICP subset of the source moved by ``T``."""
        return alignment_quality(self.icp_source, self.target.tree, T, self.fitness_dist_m)

    def reverse_fitness(self, T: np.ndarray) -> np.ndarray:
        """(H,) fraction of ``starts.points`` fixed target points within the inlier distance of
        the source moved by each of the (H, 4, 4) ``T``."""
        cfg = self.config
        dist = self.fitness_dist_m
        chosen = fixed_subset(self.target.num_dense, cfg.starts.points, cfg.seed + 2)
        points = self.target.points[chosen]
        # Into the source frame: R^T (q - t) for every point, i.e. the row vectors (q - t) R.
        back = (points[None] - T[:, None, :3, 3]) @ T[:, :3, :3]
        found, _ = self.source.tree.query(
            back.reshape(-1, 3),
            k=1,
            distance_upper_bound=dist,
            workers=query_workers(back.shape[0] * back.shape[1]),
        )
        return (found.reshape(T.shape[0], -1) <= dist).mean(axis=1)

    def pair_fitness(self, T: np.ndarray, fitness: float) -> float:
        """Mean of ``fitness`` (the source's on the target at ``T`` (4, 4)) and the target's on
        the source (:meth:`reverse_fitness`)."""
        return 0.5 * (fitness + float(self.reverse_fitness(T[None])[0]))

    def drift(self, T: np.ndarray, origin: np.ndarray) -> float:
        """Score penalty of ``T`` for its rotation from ``origin``: ``refine.drift_penalty`` per
        degree."""
        return self.config.refine.drift_penalty * rotation_angle_deg(T, origin)

    def best_distinct(
        self,
        estimates: np.ndarray,
        count: int,
        min_angle_deg: float,
        apart_from: np.ndarray | None = None,
    ) -> np.ndarray:
        """Up to ``count`` of the (H, 4, 4) ``estimates`` that explain most of the pair as they
        are (no ICP), each at least ``min_angle_deg`` from those chosen before it and from
        ``apart_from`` when given. Returns (C, 4, 4), best first."""
        as_they_are = [self.pair_fitness(E, self.quality(E)[0]) for E in estimates]
        chosen: list[np.ndarray] = []
        for index in np.argsort(as_they_are)[::-1]:
            others = chosen if apart_from is None else [apart_from, *chosen]
            if len(chosen) < count and all(
                rotation_angle_deg(estimates[index], other) >= min_angle_deg for other in others
            ):
                chosen.append(estimates[index])
        return np.array(chosen).reshape(-1, 4, 4)
