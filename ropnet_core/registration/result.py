"""What :meth:`Registrar.register` returns: the :class:`Registration` and its stage trace."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ropnet_core.registration.quality import QualitySignals

__all__ = ['CandidateTrace', 'Registration', 'StageTrace', 'format_trace']


@dataclass(frozen=True)
class CandidateTrace:
    """One candidate estimate a stage produced and how it fared.

    Attributes:
        kind: its name as in ``Registration.candidate`` ('first', 'tight', 'near', ...).
        fitness: the source's fitness on the target after refinement (before: ``nan``).
        explained: how much of the pair it explains after refinement (the mean of the source's
            fitness on the target and the target's on the source); ``nan`` when not refined.
        score: ``explained`` less its drift (what most stages compare); ``nan`` when not
            refined.
        won: whether it replaced the estimate.
        note: why it won, lost or was not refined.
        T: (4, 4) float64 the candidate after refinement; None when it was not refined.
    """

    kind: str
    fitness: float = float('nan')
    explained: float = float('nan')
    score: float = float('nan')
    won: bool = False
    note: str = ''
    T: np.ndarray | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class StageTrace:
    """One stage of a registration.

    Attributes:
        name: the stage ('prepare', 'network', 'start', 'refine', 'other_starts', 'starts',
            'features', 'network_turns', 'validation').
        seconds: time spent in it.
        ran: False when it was skipped.
        note: what it found, or why it was skipped.
        candidates: the candidates it produced, in the order they were compared.
    """

    name: str
    seconds: float = 0.0
    ran: bool = True
    note: str = ''
    candidates: tuple[CandidateTrace, ...] = ()


@dataclass(frozen=True, eq=False)
class Registration:
    """Result of :meth:`Registrar.register`.

    Attributes:
        T_target_source: (4, 4) float64 rigid transform mapping source points into the target
            frame (m); identity when no estimate could be made.
        overlap_score: (N_input,) float32 in [0, 1], the overlap score of every input source
            point: when the registration is valid, the network's score mixed with the evidence
            of the alignment (:mod:`ropnet_core.registration.overlap`), else the network's
            score alone; 0 for dropped points.
        representative_idx: (K,) int64 indices into the input source cloud of the points the
            network kept as representative overlapping points.
        fitness: fraction of the (subset of) dense source points within
            ``refine.fitness_distance_voxels`` of the target after alignment, in [0, 1].
        inlier_rmse: RMS distance of those inliers (m); ``inf`` without inliers.
        timings_s: seconds per stage: ``prepare`` (spent in this call), ``network``,
            ``refine``, ``total``; and ``features`` and ``network_turns``, the parts
            of ``refine`` that computed the feature candidates and ran the network on turned
            copies of the source, when they ran.
        valid: True when the transform is a finite rigid motion with enough inliers, the
            geometry is not degenerate and ``quality`` reaches ``validation.min_quality``.
        reason: why ``valid`` is False ('' otherwise).
        T_coarse: (4, 4) float64 the network's estimate before refinement (m).
        condition_ratio: smallest / largest eigenvalue of the point-to-plane information
            matrix at the returned transform (rotation scaled by the RMS arm, so no unit), in
            [0, 1]; near 0 when a direction is unconstrained, 0 when nothing could be measured.
        start: where the kept refinement started: ``'network'`` (``T_coarse``), ``'initial'``
            (the caller's guess) or ``'identity'``; with ``refine.all_starts`` every one of them
            is refined and the one that explains most of the pair is kept.
        restarted: True when a candidate other than ``start``'s own ICP replaced it.
        candidate: which estimate the returned one was refined from: ``'first'`` (``start``),
            ``'tight'`` (``start`` with the tight gate), ``'near'`` or ``'far'`` (an extra
            start), ``'features'`` (the feature candidate) or ``'network_turn'`` (the network's
            estimate for a turned copy of the source).
        trace: what every stage did, in order (:func:`format_trace` prints it).
        information: (6, 6) float64 point-to-plane information ``J^T W J`` at the returned
            transform, for the left twist ``[v (m), w (rad)]`` of ``T_target_source`` about the
            target frame's origin (``T_true = exp(delta) @ T_target_source``), summed over the
            Huber-weighted correspondences within the final ICP gate (1 / m^2 per unit
            residual); with a residual variance ``sigma^2`` (m^2, e.g. ``inlier_rmse ** 2``)
            ``sigma^2 * inv(information)`` approximates the covariance of that twist. Zeros
            when unknown (no estimate, fewer than six correspondences).
        network_overlap: (N_input,) float32 the network's own overlap score of every input
            source point (that of its nearest network point), before the alignment's evidence;
            None where the result was not made by :meth:`Registrar.register`.
        quality: the calibrated probability, in [0, 1], that ``T_target_source`` is within
            tolerance of the truth (2 deg, and 2 % of the cloud's extent capped at 5 cm;
            docs/quality.md); 0 when no estimate could be made; None where the result was not
            made by :meth:`Registrar.register`.
        quality_signals: what ``quality`` was computed from; None where it was not.
    """

    T_target_source: np.ndarray
    overlap_score: np.ndarray
    representative_idx: np.ndarray
    fitness: float
    inlier_rmse: float
    timings_s: dict[str, float]
    valid: bool
    reason: str = ''
    T_coarse: np.ndarray = field(default_factory=lambda: np.eye(4))
    condition_ratio: float = 0.0
    start: str = 'network'
    restarted: bool = False
    candidate: str = 'first'
    trace: tuple[StageTrace, ...] = ()
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    network_overlap: np.ndarray | None = None
    quality: float | None = None
    quality_signals: QualitySignals | None = None


def _value(value: float) -> str:
    return '-' if np.isnan(value) else f'{value:.3f}'


def format_trace(registration: Registration) -> str:
    """The stage trace of ``registration`` as text, one line per stage and per candidate.

    Example::

        refine        12.1 ms  fitness 0.612 < fallback_below_fitness 0.7
        starts        20.4 ms  3 candidates
          near        fitness 0.655 explained 0.640 score 0.630  won: beats first by > 0.05
    """
    lines = []
    for stage in registration.trace:
        status = '' if stage.ran else 'skipped: '
        lines.append(f'{stage.name:13s} {stage.seconds * 1e3:7.1f} ms  {status}{stage.note}')
        for c in stage.candidates:
            outcome = 'won' if c.won else 'lost'
            lines.append(
                f'  {c.kind:12s} fitness {_value(c.fitness)} explained {_value(c.explained)} '
                f'score {_value(c.score)}  {outcome}: {c.note}'
            )
    verdict = 'valid' if registration.valid else f'invalid: {registration.reason}'
    quality = '' if registration.quality is None else f'quality {registration.quality:.3f}, '
    lines.append(
        f'result: candidate {registration.candidate!r}, fitness {registration.fitness:.3f}, '
        f'condition ratio {registration.condition_ratio:.3g}, {quality}{verdict}'
    )
    return '\n'.join(lines)
