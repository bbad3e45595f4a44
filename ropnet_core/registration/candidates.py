"""What every candidate stage shares: the current best estimate and the stage interface.

A candidate stage (``starts``, ``features``, ``network_turns``) produces estimates
of ``T_target_source``, refines each one (:func:`~ropnet_core.registration.refinement.refine`),
scores it on the pair (:class:`ScoredPair`) and lets it replace the :class:`Best` estimate by
its own rule. To add a stage, implement :class:`CandidateStage` and put an instance in
``Registrar.stages``; stages run in that order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ropnet_core.registration.config import RegistrarConfig
from ropnet_core.registration.refinement import Refined, refine
from ropnet_core.registration.result import CandidateTrace, StageTrace
from ropnet_core.registration.scoring import ScoredPair

__all__ = ['Best', 'CandidateStage', 'Scored', 'score_candidate']


@dataclass(frozen=True)
class Scored:
    """A refined candidate and its scores.

    Attributes:
        refined: the candidate after ICP.
        explained: how much of the pair it explains (:meth:`ScoredPair.pair_fitness`).
        score: ``explained`` less its drift from its origin.
    """

    refined: Refined
    explained: float
    score: float

    def trace(self, kind: str, won: bool, note: str) -> CandidateTrace:
        """Its line in the stage trace."""
        return CandidateTrace(
            kind,
            self.refined.fitness,
            self.explained,
            self.score,
            won=won,
            note=note,
            T=self.refined.T,
        )


def score_candidate(
    pair: ScoredPair, T: np.ndarray, origin: np.ndarray, max_corr_voxels: float | None = None
) -> Scored:
    """Refine the candidate ``T`` (4, 4) and score it, its drift counted from ``origin``."""
    refined = refine(pair, T, max_corr_voxels)
    explained = pair.pair_fitness(refined.T, refined.fitness)
    return Scored(refined, explained, explained - pair.drift(refined.T, origin))


@dataclass
class Best:
    """The estimate the candidate stages try to beat (mutable: a winner replaces it).

    Attributes:
        T_start: (4, 4) where the refinement started; drift and reach are measured from it.
        refined: the current estimate.
        start: where ``T_start`` came from: 'network' or 'initial'.
        candidate: which candidate it came from ('first' until one wins).
        explained: how much of the pair it explains (set after the first refinement and by
            :meth:`start_search`).
        score: ``explained`` less its drift from ``T_start``.
    """

    T_start: np.ndarray
    refined: Refined
    start: str = 'network'
    candidate: str = 'first'
    explained: float = 0.0
    score: float = 0.0

    def start_search(self, pair: ScoredPair) -> None:
        """Score the first refinement on the pair, before any candidate is compared with it."""
        self.explained = pair.pair_fitness(self.refined.T, self.refined.fitness)
        self.score = self.explained - pair.drift(self.refined.T, self.T_start)

    def adopt(self, scored: Scored, kind: str) -> None:
        """``scored`` (from candidate ``kind``) becomes the estimate."""
        self.refined, self.candidate = scored.refined, kind
        self.explained, self.score = scored.explained, scored.score


class CandidateStage(Protocol):
    """A stage that proposes candidates after the first refinement."""

    name: str
    """Its name in the trace (and in ``Registration.timings_s`` where it times a search)."""

    def enabled(self, config: RegistrarConfig) -> bool:
        """Whether the configuration turns it on at all."""
        ...

    def run(self, pair: ScoredPair, best: Best, timings: dict[str, float]) -> StageTrace:
        """Propose, refine and compare its candidates, updating ``best``; may add the seconds
        of its search to ``timings`` under its name. Returns its trace (``ran`` False with
        the reason where its own condition does not hold)."""
        ...
