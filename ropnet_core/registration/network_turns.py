"""Network-turns stage: the network's own estimates for turned copies of the source.

Where the pair still fits below ``refine.fallback_below_fitness``, ``network_turns.count``
copies of the source sample turned ``network_turns.angle_deg`` about its centroid run through
the network in one batch against the one target (:meth:`Network.turn_estimates`, each turn
undone); the ``network_turns.candidates`` distinct estimates that explain most of the pair are
refined and one wins when its score (drift counted from its own estimate) beats the current one
by ``network_turns.margin``.
"""

from __future__ import annotations

import time

import numpy as np

from ropnet_core.registration.candidates import Best, score_candidate
from ropnet_core.registration.config import RegistrarConfig
from ropnet_core.registration.network import Network
from ropnet_core.registration.result import CandidateTrace, StageTrace
from ropnet_core.registration.scoring import ScoredPair

__all__ = ['NetworkTurnsStage']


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

    def skip_reason(self, pair: ScoredPair, best: Best) -> str:
        """Why the stage does not run on this pair ('' where it does)."""
        below = pair.config.refine.fallback_below_fitness
        if best.explained >= below:
            return f'the pair is explained {best.explained:.3f} >= {below}'
        return ''

    def run(self, pair: ScoredPair, best: Best, timings: dict[str, float]) -> StageTrace:
        """Run the copies, refine the best distinct estimates and compare them in turn."""
        tick = time.perf_counter()
        cfg = pair.config.network_turns
        reason = 'network_turns.count is 0' if not cfg.count else self.skip_reason(pair, best)
        if reason:
            return StageTrace(self.name, ran=False, note=reason)
        angle = cfg.angle_deg
        estimates = self.network.turn_estimates(pair.source, pair.target, cfg.count, angle)
        chosen = pair.best_distinct(estimates, cfg.candidates, 2.0, apart_from=best.T_start)
        timings[self.name] = time.perf_counter() - tick
        traces = tuple(self._try(pair, best, T) for T in chosen)
        note = f'{len(estimates)} estimates at {angle:g} deg, {len(chosen)} refined'
        return StageTrace(self.name, time.perf_counter() - tick, True, note, traces)

    def _try(self, pair: ScoredPair, best: Best, T: np.ndarray) -> CandidateTrace:
        margin = pair.config.network_turns.margin
        scored = score_candidate(pair, T, T)
        wins = scored.score > best.score + margin
        note = f'score vs {best.candidate} {best.score:.3f} + margin {margin}'
        if wins:
            best.adopt(scored, self.kind)
        return scored.trace(self.kind, wins, note)
