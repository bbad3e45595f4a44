"""Network-turns and rescue stages: the network's own estimates for turned copies of the source.

``network_turns.count`` copies of the source sample turned about its centroid run through the
network in one batch against the one target (:meth:`Network.turn_estimates`, each turn undone);
the ``network_turns.candidates`` distinct estimates that explain most of the pair are refined
and one wins when its score (drift counted from its own estimate) beats the current one by
``network_turns.margin``. The network-turns stage turns them ``angle_deg`` where the pair still
fits below ``refine.fallback_below_fitness``; the rescue stage ``rescue_angle_deg`` where the
pair would still be rejected for its fitness, a winner also reaching ``validation.min_fitness``.
"""

from __future__ import annotations

import time

import numpy as np

from ropnet_core.registration.candidates import Best, score_candidate
from ropnet_core.registration.config import RegistrarConfig
from ropnet_core.registration.network import Network
from ropnet_core.registration.result import CandidateTrace, StageTrace
from ropnet_core.registration.scoring import ScoredPair

__all__ = ['NetworkTurnsStage', 'RescueStage']


class NetworkTurnsStage:
    """The network on copies turned ``network_turns.angle_deg`` (candidate 'network_turn');
    times its search as ``network_turns``."""

    name = 'network_turns'
    kind = 'network_turn'

    def __init__(self, network: Network) -> None:
        self.network = network

    def enabled(self, config: RegistrarConfig) -> bool:
        """``network_turns.count`` > 0."""
        return config.network_turns.count > 0

    def angle_deg(self, config: RegistrarConfig) -> float:
        """How far the copies are turned."""
        return config.network_turns.angle_deg

    def skip_reason(self, pair: ScoredPair, best: Best) -> str:
        """Why the stage does not run on this pair ('' where it does)."""
        below = pair.config.refine.fallback_below_fitness
        if best.explained >= below:
            return f'the pair is explained {best.explained:.3f} >= {below}'
        return ''

    def wins(self, pair: ScoredPair, best: Best, scored_fitness: float) -> bool:
        """Any further condition a winner must meet (none here)."""
        return True

    def run(self, pair: ScoredPair, best: Best, timings: dict[str, float]) -> StageTrace:
        """Run the copies, refine the best distinct estimates and compare them in turn."""
        tick = time.perf_counter()
        cfg = pair.config.network_turns
        reason = 'network_turns.count is 0' if not cfg.count else self.skip_reason(pair, best)
        if reason:
            return StageTrace(self.name, ran=False, note=reason)
        angle = self.angle_deg(pair.config)
        best.network_turn_angles_deg.append(angle)
        estimates = self.network.turn_estimates(pair.source, pair.target, cfg.count, angle)
        chosen = pair.best_distinct(estimates, cfg.candidates, 2.0, apart_from=best.T_start)
        timings[self.name] = time.perf_counter() - tick
        traces = tuple(self._try(pair, best, T) for T in chosen)
        note = f'{len(estimates)} estimates at {angle:g} deg, {len(chosen)} refined'
        return StageTrace(self.name, time.perf_counter() - tick, True, note, traces)

    def _try(self, pair: ScoredPair, best: Best, T: np.ndarray) -> CandidateTrace:
        margin = pair.config.network_turns.margin
        scored = score_candidate(pair, T, T)
        wins = scored.score > best.score + margin and self.wins(pair, best, scored.refined.fitness)
        note = f'score vs {best.candidate} {best.score:.3f} + margin {margin}'
        if wins:
            best.adopt(scored, self.kind)
        return scored.trace(self.kind, wins, note)


class RescueStage(NetworkTurnsStage):
    """The network on copies turned ``network_turns.rescue_angle_deg`` where the pair would be
    rejected for its fitness (candidate 'rescue'); times its search as ``rescue``."""

    name = 'rescue'
    kind = 'rescue'

    def angle_deg(self, config: RegistrarConfig) -> float:
        """How far the copies are turned."""
        return config.network_turns.rescue_angle_deg

    def skip_reason(self, pair: ScoredPair, best: Best) -> str:
        """Off (angle 0), the pair's fitness already acceptable, or the angle already run."""
        angle = self.angle_deg(pair.config)
        min_fitness = pair.config.validation.min_fitness
        if angle <= 0:
            return 'network_turns.rescue_angle_deg is 0'
        if best.refined.fitness >= min_fitness:
            return f'fitness {best.refined.fitness:.3f} >= min_fitness {min_fitness}'
        if angle in best.network_turn_angles_deg:
            return f'the network already ran copies turned {angle:g} deg'
        return ''

    def wins(self, pair: ScoredPair, best: Best, scored_fitness: float) -> bool:
        """A rescue is of use only where it makes the pair acceptable."""
        return scored_fitness >= pair.config.validation.min_fitness
