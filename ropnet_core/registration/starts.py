"""Starts stage: ICP again from the start with a tight gate, and from near and far turns of it.

The ``starts.count`` near copies of the start (turned ``starts.angle_deg``) and, unless the
geometry is degenerate, the far turns about the target's principal axes
(``starts.turn_angles_deg``) step together (:func:`multi_start_icp`) on ``starts.points``
source points; the best distinct end poses are refined to convergence and compared with the
estimate: the tight-gate ICP with no margin, a near one by ``starts.margin`` on the score, a
far one by ``starts.turn_margin`` on the share of the pair explained.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from ropnet_core.refine import (
    condition_ratio,
    multi_start_icp,
    perturbed_starts,
    principal_axes,
    turned_starts,
)
from ropnet_core.registration.candidates import Best, score_candidate
from ropnet_core.registration.config import RegistrarConfig
from ropnet_core.registration.refinement import information_at
from ropnet_core.registration.result import CandidateTrace, StageTrace
from ropnet_core.registration.rigid import (
    RIGID_TOL,
    fixed_subset,
    project_to_rotation,
    rigidity_error,
    rotation_angle_deg,
)
from ropnet_core.registration.scoring import ScoredPair

__all__ = ['StartsStage', 'multi_start', 'start_candidates']


def _tight(config: RegistrarConfig) -> bool:
    # A tight gate equal to the wide one would repeat the first ICP exactly.
    gate = config.starts.tight_corr_voxels
    return gate > 0 and gate != config.refine.max_corr_voxels


def multi_start(pair: ScoredPair, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """``starts.iters`` coarse ICP steps of every (H, 4, 4) start together on ``starts.points``
    source points.

    Returns:
        ``(moved (H, 4, 4), fitness (H,), ranked)``: the end poses, how much of the pair each
        explains (source on target and target on source, averaged) and the indices of the
        rigid ones, best first.
    """
    cfg = pair.config
    points = pair.icp_source
    normals = pair.source.normals[pair.icp_subset]
    chosen = fixed_subset(points.shape[0], cfg.starts.points, cfg.seed + 1)
    moved, fitness, rmse = multi_start_icp(
        points[chosen],
        pair.target.points,
        pair.target.normals,
        starts,
        max_corr_dist=cfg.refine.max_corr_voxels * pair.voxel_m,
        fitness_dist=pair.fitness_dist_m,
        max_iters=cfg.starts.iters,
        target_tree=pair.target.tree,
        source_normals=normals[chosen] if cfg.refine.objective == 'symmetric' else None,
        step_damping=cfg.refine.step_damping,
    )
    fitness = 0.5 * (fitness + pair.reverse_fitness(moved))
    ranked = [
        int(i) for i in np.lexsort((rmse, -fitness)) if rigidity_error(moved[i]) <= RIGID_TOL
    ]
    return moved, fitness, ranked


def start_candidates(
    pair: ScoredPair, T: np.ndarray, turns: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The extra starts worth refining: end poses of the multi-start stage around ``T``.

    Near: the best ``starts.candidates`` distinct ones (more than 1 deg apart) within
    ``starts.reach_deg`` of ``T``. Far (only with ``turns``): the best
    ``starts.turn_candidates`` more than 5 deg from ``T``, the near ones and each other.

    Returns:
        ``(near (C, 4, 4), far (F, 4, 4), far_fitness (F,))``: rigid transforms, best first,
        and how much of the pair each far one explains after the multi-start stage.
    """
    cfg = pair.config.starts
    points = pair.icp_source
    points = points[fixed_subset(points.shape[0], cfg.points, pair.config.seed + 1)]
    pivot = T[:3, :3] @ points.mean(axis=0) + T[:3, 3]
    starts = perturbed_starts(T, pivot, cfg.count, np.deg2rad(cfg.angle_deg))[1:]
    if turns and cfg.turn_candidates:
        axes = principal_axes(pair.target.points)
        far_starts = turned_starts(T, pivot, axes, np.deg2rad(cfg.turn_angles_deg))
        starts = np.concatenate([starts, far_starts])
    if not len(starts):
        return np.zeros((0, 4, 4)), np.zeros((0, 4, 4)), np.zeros(0)
    moved, fitness, ranked = multi_start(pair, starts)
    near: list[np.ndarray] = []
    for index in ranked:
        pose = moved[index]
        if (
            len(near) < cfg.candidates
            and index < cfg.count
            and rotation_angle_deg(pose, T) <= cfg.reach_deg
            and all(rotation_angle_deg(pose, other) >= 1.0 for other in near)
        ):
            near.append(project_to_rotation(pose))
    far: list[np.ndarray] = []
    far_fitness: list[float] = []
    for index in ranked:
        pose = moved[index]
        if (
            len(far) < cfg.turn_candidates
            and index >= cfg.count
            and all(rotation_angle_deg(pose, other) >= 5.0 for other in [T, *near, *far])
        ):
            far.append(project_to_rotation(pose))
            far_fitness.append(float(fitness[index]))
    return np.array(near).reshape(-1, 4, 4), np.array(far).reshape(-1, 4, 4), np.array(far_fitness)


class StartsStage:
    """The tight-gate ICP and the near and far starts (candidates 'tight', 'near', 'far')."""

    name = 'starts'

    def enabled(self, config: RegistrarConfig) -> bool:
        """On with any near start, far candidate or a tight gate."""
        return config.starts.count > 0 or config.starts.turn_candidates > 0 or _tight(config)

    def run(self, pair: ScoredPair, best: Best, timings: dict[str, float]) -> StageTrace:
        """Refine the candidates in turn; each winner becomes the estimate the next must beat."""
        tick = time.perf_counter()
        cfg = pair.config
        if not self.enabled(cfg):
            return StageTrace(self.name, ran=False, note='no starts configured')
        if best.refined.information is None:
            information = information_at(pair, best.refined.T)
            best.refined = replace(best.refined, information=information)
        ratio = condition_ratio(best.refined.information)
        turns = ratio >= cfg.validation.min_condition_ratio
        near, far, far_fit = self.candidates(pair, best.T_start, turns)
        tries = [('tight', best.T_start, 0.0)] if _tight(cfg) else []
        tries += [('near', c, 0.0) for c in near] + [('far', c, f) for c, f in zip(far, far_fit)]
        traces = [self._try(pair, best, kind, T, before) for kind, T, before in tries]
        note = f'{len(near)} near, {len(far)} far' + (
            '' if turns else f' (no far turns: condition ratio {ratio:.2g} is degenerate)'
        )
        return StageTrace(self.name, time.perf_counter() - tick, True, note, tuple(traces))

    def candidates(
        self, pair: ScoredPair, T: np.ndarray, turns: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The near and far poses worth refining around ``T`` (:func:`start_candidates`); a
        subclass may propose others and keep the comparison rules."""
        return start_candidates(pair, T, turns)

    @staticmethod
    def _try(
        pair: ScoredPair, best: Best, kind: str, T: np.ndarray, before: float
    ) -> CandidateTrace:
        cfg = pair.config
        turn_margin = cfg.starts.turn_margin
        if kind == 'far' and before < best.explained - turn_margin:
            # Too far behind to end clearly ahead: not worth refining.
            return CandidateTrace(
                kind, note=f'{before:.3f} after the multi-start stage, too far behind'
            )
        gate = cfg.starts.tight_corr_voxels if kind == 'tight' else None
        scored = score_candidate(pair, T, best.T_start, gate)
        if kind == 'far':
            wins = scored.explained > best.explained + turn_margin
            note = f'explained vs {best.explained:.3f} + turn margin {turn_margin}'
        else:
            # The tight gate refines the same start: no margin. A near start must beat the
            # first estimate (or the tight one) by the start margin, one after a winning near
            # start only that one.
            margin = (
                0.0 if kind == 'tight' or best.candidate in ('near', 'far') else cfg.starts.margin
            )
            wins = scored.score > best.score + margin
            note = f'score vs {best.candidate} {best.score:.3f} + margin {margin}'
        if wins:
            best.adopt(scored, kind)
        return scored.trace(kind, wins, note)
