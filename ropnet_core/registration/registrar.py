"""The :class:`Registrar`: ROPNet as a scan aligner, real clouds of any size and scale in.

``Registrar.register(source, target)`` is the list of its stages:

1. prepare each cloud (unless given a :class:`PreparedCloud`) (:mod:`.preparation`);
2. run the network on the pair under one similarity, its estimate back in metres
   (:mod:`.network`);
3. refine with point-to-plane ICP from the network's estimate or, when it explains more of the
   source, the caller's ``initial`` (:mod:`.refinement`);
4. where the result still leaves much of the pair unexplained and its calibrated quality
   (:mod:`.quality`) is not already high, the candidate stages in turn (``Registrar.stages``):
   the tight-gate ICP and the near and far starts (:mod:`.starts`), the FPFH / FGR candidate
   (:mod:`.features`) and the network on turned copies of the source (:mod:`.network_turns`);
   each refines its candidates and lets one replace the estimate by its own rule
   (:mod:`.scoring`);
5. validate: a finite rigid motion with enough inliers on geometry that constrains all six
   degrees of freedom, with a calibrated quality (:mod:`.quality`) of at least
   ``validation.min_quality``, else ``valid`` is False with the reason (:mod:`.validation`).
   No field is ever NaN;
6. score the overlap: the network's per-point scores, sharpened by the distance of each source
   point to the target once the registration is valid (:mod:`.overlap`).

Every stage is recorded in ``Registration.trace`` (:func:`format_trace` prints it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ropnet_core.errors import InputError
from ropnet_core.model import ROPNet
from ropnet_core.preprocess import PreparedCloud
from ropnet_core.refine import condition_ratio
from ropnet_core.registration.candidates import Best, CandidateStage
from ropnet_core.registration.config import RegistrarConfig
from ropnet_core.registration.features import FeaturesStage
from ropnet_core.registration.network import Network, NetworkEstimate
from ropnet_core.registration.network_turns import NetworkTurnsStage
from ropnet_core.registration.overlap import aligned_overlap
from ropnet_core.registration.preparation import prepare
from ropnet_core.registration.quality import (
    QualityModel,
    QualitySignals,
    load_quality_model,
    quality_signals,
)
from ropnet_core.registration.refinement import (
    Refined,
    choose_start,
    information_at,
    other_starts,
    refine,
)
from ropnet_core.registration.result import CandidateTrace, Registration, StageTrace
from ropnet_core.registration.rigid import RIGID_TOL, project_to_rotation, rigidity_error
from ropnet_core.registration.scoring import ScoredPair
from ropnet_core.registration.starts import StartsStage
from ropnet_core.registration.validation import NOT_RIGID, invalid_reason

__all__ = ['Registrar', 'default_stages']


def default_stages(network: Network) -> list[CandidateStage]:
    """The candidate stages in the order they run: starts, features, network turns."""
    return [StartsStage(), FeaturesStage(), NetworkTurnsStage(network)]


@dataclass
class _Log:
    """Timings and the trace of one registration as they are filled."""

    started: float
    timings: dict[str, float] = field(default_factory=dict)
    trace: list[StageTrace] = field(default_factory=list)

    def stage(
        self,
        name: str,
        since: float,
        note: str = '',
        timed: bool = True,
        candidates: tuple[CandidateTrace, ...] = (),
    ) -> None:
        seconds = time.perf_counter() - since
        if timed:
            self.timings[name] = seconds
        self.trace.append(StageTrace(name, seconds, True, note, candidates))


def _information(pair: ScoredPair, refined: Refined) -> tuple[float, np.ndarray]:
    """The condition ratio and the metric information matrix at the kept estimate.

    The matrix is ICP's (or, where ICP did not run or was discarded, the same matrix computed
    there, so that the degeneracy check does not depend on ``refine.enabled``). ICP returns it
    normalised and about its own centre; the ratio is taken from it as it is, and
    :func:`_metric_information` rescales it to the twist of :attr:`Registration.information`.
    """
    information = refined.information
    if information is None:
        information = information_at(pair, refined.T)
    return condition_ratio(information), _metric_information(pair, refined.T, information)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _metric_information(pair: ScoredPair, T: np.ndarray, normalised: np.ndarray) -> np.ndarray:
    """(6, 6) ``J^T W J`` for the left twist ``[v, w]`` at the target origin (m, rad) from
    ICP's ``J^T W J / sum(W)``, whose rotation is about the centroid ``c`` of the matched target
    points and scaled by the RMS arm ``s`` (:func:`ropnet_core.refine.point_to_plane_icp`).

    ICP does not return ``c``, ``s`` or ``sum(W)``; one nearest-neighbour query at ``T`` with
    the final gate recovers them (the matrix itself is not computed again). ICP's step is
    ``x = [s w, v - c x w]``, so the information of ``[v, w]`` is ``D^T A D`` with
    ``D = [[0, s I], [I, -[c]x]]`` and ``A = sum(W) * normalised``. Zeros when unknown.
    """
    normalised = np.asarray(normalised, dtype=np.float64)
    if normalised.shape != (6, 6) or not np.isfinite(normalised).all() or not normalised.any():
        return np.zeros((6, 6))
    gate = pair.config.refine.final_corr_voxels * pair.voxel_m
    target = pair.target
    moved = pair.icp_source @ T[:3, :3].T + T[:3, 3]
    dist, idx = target.tree.query(moved, k=1, distance_upper_bound=gate)
    matched = dist <= gate
    if matched.sum() < 6:
        return np.zeros((6, 6))
    p, q, n = moved[matched], target.points[idx[matched]], target.normals[idx[matched]]
    residual = np.abs(np.einsum('ij,ij->i', p - q, n))
    delta = gate / 3.0  # ICP's default Huber threshold
    weight = float(np.where(residual <= delta, 1.0, delta / np.maximum(residual, 1e-300)).sum())
    centre = q.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.einsum('ij,ij->i', p - centre, p - centre)))) or 1.0
    D = np.zeros((6, 6))
    D[:3, 3:] = spread * np.eye(3)
    D[3:, :3] = np.eye(3)
    D[3:, 3:] = -_skew(centre)
    information = weight * (D.T @ normalised @ D)
    return 0.5 * (information + information.T)


def _checked_initial(initial: np.ndarray | None) -> np.ndarray | None:
    if initial is None:
        return None
    initial = np.asarray(initial, dtype=np.float64)
    if rigidity_error(initial) > RIGID_TOL:
        raise InputError(
            'initial must be a finite (4, 4) rigid transform, got '
            f'{np.array2string(initial, precision=3)}'
        )
    return project_to_rotation(initial)


class Registrar:
    """Registers real point clouds with ROPNet and point-to-plane ICP.

    Args:
        config: behaviour; None = defaults.
        model: the network to use (see :class:`Network`); None loads
            ``config.network.checkpoint`` (or the packaged default).
        quality: the quality model; None loads ``config.validation.quality_model`` (or the
            packaged one).

    Raises:
        CheckpointError: ``model`` is None and the checkpoint is missing or does not match,
            or ``quality`` is None and the quality model cannot be read.
    """

    def __init__(
        self,
        config: RegistrarConfig | None = None,
        model: ROPNet | None = None,
        quality: QualityModel | None = None,
    ) -> None:
        self.config = config or RegistrarConfig()
        self.quality = quality or load_quality_model(self.config.validation.quality_model)
        """The calibrated model of :attr:`Registration.quality`."""
        self.min_quality = float(self.config.validation.min_quality)
        """The smallest valid quality (``validation.min_quality``; 0 = no quality gate)."""
        self.network = Network(self.config.network, model)
        """The network as the registrar runs it (device, bf16, compilation)."""
        self.stages: list[CandidateStage] = default_stages(self.network)
        """The candidate stages after the first refinement, in order (add one here)."""

    @property
    def device(self) -> torch.device:
        """The network's device."""
        return self.network.device

    @property
    def bf16(self) -> bool:
        """Whether the network runs under bf16 autocast (``network.bf16`` resolved)."""
        return self.network.bf16

    @property
    def model(self) -> ROPNet:
        """The network run (under bf16 a copy with bf16 linear weights)."""
        return self.network.model

    @property
    def compiled(self) -> bool:
        """Whether the network was compiled (``network.compile`` and a compiler available)."""
        return self.network.compiled

    def warm_up(self) -> float:
        """Run the network once on a random pair of ``preparation.num_points`` points, so that a
        compiled network compiles now and not on the first real frame (Inductor specialises on
        the point count: smaller frames compile once more). Returns the seconds it took."""
        return self.network.warm_up(self.config.preparation.num_points, self.config.seed)

    def prepare(self, cloud: np.ndarray) -> PreparedCloud:
        """Preprocess one frame (m, sensor frame) for use as source or target (reusable); see
        :func:`~ropnet_core.registration.preparation.prepare`.

        Raises:
            InputError: wrong shape or dtype, or too few usable points.
        """
        return prepare(cloud, self.config.preparation, self.config.seed)

    def register(
        self,
        source: np.ndarray | PreparedCloud,
        target: np.ndarray | PreparedCloud,
        initial: np.ndarray | None = None,
    ) -> Registration:
        """Estimate ``T_target_source`` (see the module docstring).

        Args:
            source: the cloud to move, (N, 3) / (N, 6) array or :class:`PreparedCloud`.
            target: the reference cloud, likewise.
            initial: optional (4, 4) rigid guess of ``T_target_source`` (m), e.g. the last
                relative motion of a sequence; the refinement starts from it when it explains
                more of the source. The network still runs and ``T_coarse`` is its estimate.

        Returns:
            :class:`Registration`; an unusable estimate comes back with ``valid`` False.

        Raises:
            InputError: an array cannot be prepared (see :meth:`prepare`), or ``initial`` is
                not a finite (4, 4) rigid transform.
        """
        log = _Log(time.perf_counter())
        initial = _checked_initial(initial)

        # 1. Prepare (work already done for a PreparedCloud is not repeated).
        src = source if isinstance(source, PreparedCloud) else self.prepare(source)
        tgt = target if isinstance(target, PreparedCloud) else self.prepare(target)
        log.stage('prepare', log.started, f'{src.num_dense} / {tgt.num_dense} dense points')

        # 2. Network on the pair under one similarity, its estimate in metres.
        tick = time.perf_counter()
        estimate = self.network.estimate(src, tgt)
        log.stage('network', tick, 'rigid' if estimate.T is not None else NOT_RIGID)
        if estimate.T is None and initial is None and not self.config.refine.all_starts:
            return self._unusable(log, src, estimate)

        # 3. ICP from the better start; 4. the candidate stages where it still fits poorly.
        tick = time.perf_counter()
        pair = ScoredPair.of(src, tgt, self.config)
        best = self._first_refinement(pair, estimate.T, initial, log)
        ratio, information, signals, quality = self._assess(pair, estimate, best, log)
        if self._candidate_stages(pair, best, log, quality):
            ratio, information, signals, quality = self._assess(pair, estimate, best, log)
        log.timings['refine'] = time.perf_counter() - tick

        # 5. Validate; a valid alignment sharpens the network's overlap scores.
        reason = self._validate(pair, estimate, best.refined, ratio, quality, log)
        registration = self._result(log, src, estimate, best, reason, ratio, information, pair)
        return replace(registration, quality=quality, quality_signals=signals)

    def _assess(
        self, pair: ScoredPair, estimate: NetworkEstimate, best: Best, log: _Log
    ) -> tuple[float, np.ndarray, QualitySignals, float]:
        """The condition ratio, metric information matrix, quality signals and quality of the
        current estimate."""
        ratio, information = _information(pair, best.refined)
        signals = self._signals(pair, estimate, best, ratio, information, log)
        return ratio, information, signals, self.quality.probability(signals)

    def _signals(
        self,
        pair: ScoredPair,
        estimate: NetworkEstimate,
        best: Best,
        ratio: float,
        information: np.ndarray,
        log: _Log,
    ) -> QualitySignals:
        """The quality's signals at the kept estimate (:func:`quality_signals`)."""
        T = best.refined.T
        return quality_signals(
            fitness=float(best.refined.fitness),
            reverse_fitness=float(pair.reverse_fitness(T[None])[0]),
            rmse_voxels=float(best.refined.rmse) / pair.voxel_m,
            rmse_m=float(best.refined.rmse),
            information=information,
            T=T,
            T_coarse=estimate.T,
            condition_ratio=ratio,
            network_overlap=float(np.mean(estimate.overlap)) if estimate.overlap.size else 0.0,
            candidate=best.candidate,
            start=best.start,
            trace=log.trace,
            extent_m=pair.extent_m,
        )

    def _unusable(
        self, log: _Log, source: PreparedCloud, estimate: NetworkEstimate
    ) -> Registration:
        """The invalid registration when neither the network nor the caller gave a rigid
        estimate: identity, no inliers."""
        log.timings['refine'] = 0.0
        unusable = Best(np.eye(4), Refined(np.eye(4), 0.0, float('inf')))
        return replace(self._result(log, source, estimate, unusable, NOT_RIGID, 0.0), quality=0.0)

    def _validate(
        self,
        pair: ScoredPair,
        estimate: NetworkEstimate,
        refined: Refined,
        ratio: float,
        quality: float,
        log: _Log,
    ) -> str:
        """Why the registration is invalid ('' when valid), recorded in the trace."""
        tick = time.perf_counter()
        reason = invalid_reason(
            self.config.validation,
            overlap_finite=estimate.overlap_finite,
            fitness=float(refined.fitness),
            condition_ratio=ratio,
            fitness_dist_m=pair.fitness_dist_m,
            quality=quality,
            min_quality=self.min_quality,
        )
        note = reason or f'valid, condition ratio {ratio:.3g}, quality {quality:.3f}'
        log.stage('validation', tick, note, False)
        return reason

    def _first_refinement(
        self, pair: ScoredPair, T_network: np.ndarray | None, initial: np.ndarray | None, log: _Log
    ) -> Best:
        """ICP from the start (:func:`choose_start`), or the start's quality without ICP."""
        tick = time.perf_counter()
        if T_network is None and initial is None:
            T_start, start, why = np.eye(4), 'identity', 'no rigid network estimate or initial'
        else:
            T_start, start, why = choose_start(pair, T_network, initial)
        log.stage('start', tick, f'{start} ({why})', timed=False)
        tick = time.perf_counter()
        cfg = self.config.refine
        if cfg.enabled and cfg.max_iters > 0:
            refined = refine(pair, T_start)
            note = f'fitness {refined.fitness:.3f}' + (
                '' if refined.information is not None else ' (ICP result discarded)'
            )
            explained = pair.pair_fitness(refined.T, refined.fitness)
            first = CandidateTrace(
                start,
                refined.fitness,
                explained,
                explained,
                won=True,
                note='the first refinement',
                T=refined.T,
            )
            log.stage('refine', tick, note, timed=False, candidates=(first,))
            best = Best(T_start, refined, start=start, explained=explained)
        else:
            refined = Refined(T_start, *pair.quality(T_start))
            log.trace.append(StageTrace('refine', ran=False, note='refinement is off'))
            best = Best(T_start, refined, start=start)
        if cfg.enabled and cfg.max_iters > 0 and cfg.all_starts:
            log.trace.append(self._other_starts(pair, best, T_network, initial))
        return best

    def _other_starts(
        self,
        pair: ScoredPair,
        best: Best,
        T_network: np.ndarray | None,
        initial: np.ndarray | None,
    ) -> StageTrace:
        """ICP from each start :func:`choose_start` passed over (``refine.all_starts``); one
        that explains more of the pair than the first refinement replaces it as the start."""
        tick = time.perf_counter()
        explained = best.explained
        candidates = []
        for name, T in other_starts(best.T_start, T_network, initial):
            refined = refine(pair, T)
            candidate_explained = pair.pair_fitness(refined.T, refined.fitness)
            won = candidate_explained > explained
            candidates.append(
                CandidateTrace(
                    name,
                    refined.fitness,
                    candidate_explained,
                    candidate_explained,
                    won=won,
                    note='explains more of the pair' if won else 'explains no more',
                    T=refined.T,
                )
            )
            if won:
                best.T_start, best.refined, best.start = T, refined, name
                best.explained = explained = candidate_explained
        return StageTrace(
            'other_starts',
            time.perf_counter() - tick,
            True,
            f'kept {best.start}',
            tuple(candidates),
        )

    def _candidate_stages(self, pair: ScoredPair, best: Best, log: _Log, quality: float) -> bool:
        """Every candidate stage in turn, where the first refinement (of calibrated ``quality``)
        leaves the pair poorly explained (below ``refine.fallback_below_fitness``) and is not
        plainly right (below ``refine.fallback_below_quality``), and any stage is enabled.
        Returns whether they ran."""
        cfg = self.config
        below = cfg.refine.fallback_below_fitness
        confident = cfg.refine.fallback_below_quality
        skip = ''
        if not (cfg.refine.enabled and cfg.refine.max_iters > 0):
            skip = 'refinement is off'
        elif not any(stage.enabled(cfg) for stage in self.stages):
            skip = 'no candidate stage is enabled'
        elif best.refined.fitness >= below:
            skip = f'fitness {best.refined.fitness:.3f} >= refine.fallback_below_fitness {below}'
        elif confident < 1.0 and quality >= confident:
            skip = f'quality {quality:.3f} >= refine.fallback_below_quality {confident}'
        if skip:
            log.trace.extend(StageTrace(s.name, ran=False, note=skip) for s in self.stages)
            return False
        best.start_search(pair)
        for stage in self.stages:
            log.trace.append(stage.run(pair, best, log.timings))
        return True

    def _result(
        self,
        log: _Log,
        source: PreparedCloud,
        estimate: NetworkEstimate,
        best: Best,
        reason: str,
        ratio: float,
        information: np.ndarray | None = None,
        pair: ScoredPair | None = None,
    ) -> Registration:
        """The :class:`Registration` of ``best``, with the timings and trace; with ``pair`` the
        published overlap scores are sharpened by the alignment (:func:`aligned_overlap`), else
        they are the network's."""
        network_overlap = source.input_values(estimate.overlap)
        overlap = network_overlap
        if pair is not None:
            overlap = aligned_overlap(pair, best.refined.T, network_overlap, valid=not reason)
        log.timings['total'] = time.perf_counter() - log.started
        # The unusable registration's identity is returned as it is, every estimate as a rotation.
        T = best.refined.T if reason == NOT_RIGID else project_to_rotation(best.refined.T)
        return Registration(
            T_target_source=T,
            overlap_score=overlap,
            network_overlap=network_overlap,
            representative_idx=source.dense_to_input[source.sample_idx[estimate.representative]],
            fitness=float(best.refined.fitness),
            inlier_rmse=float(best.refined.rmse),
            timings_s=log.timings,
            valid=not reason,
            reason=reason,
            T_coarse=np.eye(4) if estimate.T is None else estimate.T,
            condition_ratio=ratio,
            start=best.start,
            restarted=best.candidate != 'first',
            candidate=best.candidate,
            trace=tuple(log.trace),
            information=np.zeros((6, 6)) if information is None else information,
        )
