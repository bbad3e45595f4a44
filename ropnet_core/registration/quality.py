"""Quality stage: the probability that a registration is within tolerance.

:attr:`Registration.quality` is a logistic model of scale-free signals the Registrar already has
(:class:`QualitySignals`): how much of the pair the result explains and how tightly, whether the
network's estimate and the other candidates agree with it, the network's overlap scores and how
well the matched geometry constrains the motion. The model is fitted on tuning pairs by
``benchmarks/fit_quality.py`` and shipped as ``ropnet_core/weights/quality.json``
(docs/quality.md). "Within tolerance" is :func:`within_tolerance`: rotation error at most
``ROTATION_TOL_DEG`` and translation error at most ``EXTENT_TOL`` of the cloud's extent, capped
at ``TRANSLATION_CAP_M``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import astuple, dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ropnet_core.errors import CheckpointError
from ropnet_core.registration.result import StageTrace
from ropnet_core.registration.rigid import rotation_angle_deg

__all__ = [
    'EXTENT_TOL',
    'FEATURES',
    'ROTATION_TOL_DEG',
    'TRANSLATION_CAP_M',
    'QualityModel',
    'QualitySignals',
    'default_quality_path',
    'fit_logistic',
    'load_quality_model',
    'quality_signals',
    'translation_tolerance',
    'within_tolerance',
]

ROTATION_TOL_DEG = 2.0
"""Largest rotation error (deg) of a registration within tolerance."""
EXTENT_TOL = 0.02
"""Largest translation error of a registration within tolerance, as a share of the extent."""
TRANSLATION_CAP_M = 0.05
"""Cap on that translation error (m): binds for clouds larger than 2.5 m (rooms, streets)."""


@dataclass(frozen=True)
class QualitySignals:
    """What the quality is computed from; every field is free of the cloud's scale.

    Attributes:
        fitness: the source's inlier fraction on the target (within one voxel).
        reverse_fitness: the target's inlier fraction on the source (fixed subset).
        rmse_voxels: the inliers' RMS distance in voxels, in [0, 1].
        log_coarse_angle: ``log1p`` of the angle (deg) between the network's estimate and the
            result.
        log_condition: ``log10`` of the information matrix's condition ratio (>= -6).
        log_rotation_std: ``log10`` of the largest standard deviation (deg) of the rotation
            that ``inlier_rmse^2 * inv(information)`` predicts, in [-4, log10(180)].
        network_overlap: the mean of the network's overlap scores of the source.
        candidate_first: 1 when the result is its start's own ICP (no candidate replaced it).
        start_network: 1 when that start was the network's estimate.
        fallback_ran: 1 when the candidate stages ran (the first refinement fitted poorly).
        runner_up_gap: how much more of the pair the result explains than the best candidate
            that lost (other starts and candidate stages), clipped to [-0.2, 0.5]; 0.5 when no
            candidate was compared.
        rival_gap: the same against the refined candidates that ended outside the tolerance
            of the result (:func:`within_tolerance`): a rival pose that explains the pair
            about as well makes the result ambiguous (a symmetric shape, a turn the geometry
            barely sees), where a candidate that converged to the result confirms it; 0.5 when
            every other refined candidate ended within tolerance of the result, 0 when no
            other candidate was refined (nothing confirms it).
        log_translation_std: ``log10`` of the largest standard deviation of the translation
            that ``inlier_rmse^2 * inv(information)`` predicts, as a share of the translation
            tolerance (:func:`translation_tolerance`), in [-4, 3]: above 0 where a direction
            (the axis of a corridor) is constrained less than the tolerance asks.
    """

    fitness: float
    reverse_fitness: float
    rmse_voxels: float
    log_coarse_angle: float
    log_condition: float
    log_rotation_std: float
    network_overlap: float
    candidate_first: float
    start_network: float
    fallback_ran: float
    runner_up_gap: float
    rival_gap: float
    log_translation_std: float

    def vector(self) -> np.ndarray:
        """(F,) float64 in the order of :data:`FEATURES`."""
        return np.array(astuple(self), dtype=np.float64)


FEATURES: tuple[str, ...] = tuple(f.name for f in fields(QualitySignals))
"""The names of the signals, in the order of :meth:`QualitySignals.vector`."""


def _runner_up_gap(trace: tuple[StageTrace, ...] | list[StageTrace], explained: float) -> float:
    losers = [
        c.explained
        for stage in trace
        for c in stage.candidates
        if not c.won and math.isfinite(c.explained)
    ]
    if not losers:
        return 0.5
    return float(np.clip(explained - max(losers), -0.2, 0.5))


def _rival_gap(
    trace: tuple[StageTrace, ...] | list[StageTrace],
    T: np.ndarray,
    explained: float,
    extent_m: float,
) -> float:
    refined = [
        c
        for stage in trace
        for c in stage.candidates
        if c.T is not None and math.isfinite(c.explained)
    ]
    if len(refined) < 2:  # the result alone
        return 0.0
    rivals = [c.explained for c in refined if not within_tolerance(c.T, T, extent_m)]
    if not rivals:
        return 0.5
    return float(np.clip(explained - max(rivals), -0.2, 0.5))


def _largest_std(information: np.ndarray, rmse_m: float, block: slice) -> float | None:
    """The largest standard deviation of one block (``slice(0, 3)`` translation in m,
    ``slice(3, 6)`` rotation in rad) of ``rmse_m^2 * inv(information)`` ((6, 6), twist
    ``[v, w]``); None when the matrix is unknown or singular."""
    information = np.asarray(information, dtype=np.float64)
    if information.shape != (6, 6) or not np.isfinite(information).all() or not information.any():
        return None
    if not math.isfinite(rmse_m):
        return None
    try:
        covariance = np.linalg.inv(information)[block, block] * rmse_m**2
    except np.linalg.LinAlgError:
        return None
    largest = float(np.linalg.eigvalsh(0.5 * (covariance + covariance.T)).max())
    if not math.isfinite(largest) or largest < 0:
        return None
    return math.sqrt(largest)


def _rotation_std_deg(information: np.ndarray, rmse_m: float) -> float:
    """The largest rotation standard deviation (deg), in [1e-4, 180]; 180 when unknown."""
    std = _largest_std(information, rmse_m, slice(3, 6))
    return 180.0 if std is None else float(np.clip(math.degrees(std), 1e-4, 180.0))


def _log_translation_std(information: np.ndarray, rmse_m: float, extent_m: float) -> float:
    """``log10`` of the largest translation standard deviation over the translation
    tolerance of ``extent_m``, in [-4, 3]; 3 when unknown."""
    std = _largest_std(information, rmse_m, slice(0, 3))
    tolerance = translation_tolerance(extent_m)
    if std is None or not tolerance > 0:
        return 3.0
    return float(np.clip(math.log10(max(std / tolerance, 1e-300)), -4.0, 3.0))


def quality_signals(
    *,
    fitness: float,
    reverse_fitness: float,
    rmse_voxels: float,
    rmse_m: float,
    information: np.ndarray,
    T: np.ndarray,
    T_coarse: np.ndarray | None,
    condition_ratio: float,
    network_overlap: float,
    candidate: str,
    start: str,
    trace: tuple[StageTrace, ...] | list[StageTrace],
    extent_m: float,
) -> QualitySignals:
    """The signals of one registration.

    Args:
        fitness: the source's inlier fraction at ``T``.
        reverse_fitness: the target's inlier fraction at ``T``.
        rmse_voxels: the inlier RMSE at ``T`` in voxels (``inf`` without inliers).
        rmse_m: the same in metres.
        information: (6, 6) ``Registration.information`` at ``T``.
        T: (4, 4) the returned transform.
        T_coarse: (4, 4) the network's estimate, None when it was not rigid.
        condition_ratio: of the information matrix at ``T``.
        network_overlap: the mean of the network's overlap scores.
        candidate: ``Registration.candidate``.
        start: ``Registration.start``.
        trace: the stage trace so far (its refined candidates with their poses).
        extent_m: the target's extent (m, bounding-box diagonal), for the tolerance.
    """
    angle = 180.0 if T_coarse is None else rotation_angle_deg(T, T_coarse)
    rmse = float(rmse_voxels) if math.isfinite(rmse_voxels) else 1.0
    explained = 0.5 * (fitness + reverse_fitness)
    fallback = any(s.ran and s.name in ('starts', 'features', 'network_turns') for s in trace)
    return QualitySignals(
        fitness=float(fitness),
        reverse_fitness=float(reverse_fitness),
        rmse_voxels=float(np.clip(rmse, 0.0, 1.0)),
        log_coarse_angle=math.log1p(angle),
        log_condition=math.log10(max(float(condition_ratio), 1e-6)),
        log_rotation_std=math.log10(_rotation_std_deg(information, rmse_m)),
        network_overlap=float(network_overlap) if math.isfinite(network_overlap) else 0.0,
        candidate_first=float(candidate == 'first'),
        start_network=float(start == 'network'),
        fallback_ran=float(fallback),
        runner_up_gap=_runner_up_gap(trace, explained),
        rival_gap=_rival_gap(trace, T, explained, extent_m),
        log_translation_std=_log_translation_std(information, rmse_m, extent_m),
    )


@dataclass(frozen=True)
class QualityModel:
    """Logistic model of the standardised signals ``z = (x - mean) / scale`` and their
    pairwise products: ``quality = sigmoid(intercept + coef . z + z . pairwise . z)``.

    Attributes:
        features: the signal names of ``x``, a subset of :data:`FEATURES` in any order.
        mean: (F,) the tuning signals' means.
        scale: (F,) their standard deviations (positive).
        coef: (F,) the coefficients of the standardised signals.
        intercept: the intercept.
        threshold: the smallest valid quality chosen with it (``validation.min_quality``
            None), in [0, 1].
        info: how it was fitted (data, tolerance, threshold), for the record only.
        pairwise: (F, F) the coefficients of the products ``z_i z_j`` (diagonal: of the squares
            alone, as ``benchmarks/fit_quality.py`` fits it); None = a linear model.
    """

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float
    threshold: float
    info: dict[str, Any]
    pairwise: np.ndarray | None = None

    def probability(self, signals: QualitySignals) -> float:
        """The quality in [0, 1] of one registration's ``signals``."""
        return float(self.probabilities(signals.vector()[None])[0])

    def probabilities(self, X: np.ndarray) -> np.ndarray:
        """(M,) qualities of the (M, len(FEATURES)) signal vectors ``X`` (rows of
        :meth:`QualitySignals.vector`)."""
        columns = [FEATURES.index(name) for name in self.features]
        z = (np.asarray(X, dtype=np.float64)[:, columns] - self.mean) / self.scale
        logit = self.intercept + z @ self.coef
        if self.pairwise is not None:
            logit = logit + np.einsum('mi,ij,mj->m', z, self.pairwise, z)
        logit = np.clip(logit, -50.0, 50.0)
        return 1.0 / (1.0 + np.exp(-logit))

    def to_dict(self) -> dict[str, Any]:
        """Its JSON form (:func:`load_quality_model` reads it back)."""
        return {
            'features': list(self.features),
            'mean': self.mean.tolist(),
            'scale': self.scale.tolist(),
            'coef': self.coef.tolist(),
            'intercept': float(self.intercept),
            'threshold': float(self.threshold),
            'pairwise': None if self.pairwise is None else self.pairwise.tolist(),
            'info': self.info,
        }

    @classmethod
    def from_dict(cls, data: Any, where: str = 'quality model') -> QualityModel:
        """The model of :meth:`to_dict`'s form.

        Raises:
            CheckpointError: a key is missing, a feature unknown or a number not finite.
        """
        try:
            names = tuple(str(name) for name in data['features'])
            arrays = [np.asarray(data[k], dtype=np.float64) for k in ('mean', 'scale', 'coef')]
            intercept = float(data['intercept'])
            threshold = float(data['threshold'])
            info = dict(data.get('info', {}))
            pairwise = data.get('pairwise')
            pairwise = None if pairwise is None else np.asarray(pairwise, dtype=np.float64)
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise CheckpointError(f'{where}: not a quality model ({err!r})') from err
        unknown = sorted(set(names) - set(FEATURES))
        if unknown or not names or len(set(names)) != len(names):
            raise CheckpointError(f'{where}: bad features {list(names)} (known: {FEATURES})')
        if any(a.shape != (len(names),) or not np.isfinite(a).all() for a in arrays):
            raise CheckpointError(f'{where}: mean, scale and coef must be {len(names)} numbers')
        if not math.isfinite(intercept) or (arrays[1] <= 0).any():
            raise CheckpointError(f'{where}: the intercept must be finite and scales positive')
        if not 0.0 <= threshold <= 1.0:
            raise CheckpointError(f'{where}: threshold must be in [0, 1], got {threshold}')
        shape = (len(names), len(names))
        if pairwise is not None and (pairwise.shape != shape or not np.isfinite(pairwise).all()):
            raise CheckpointError(f'{where}: pairwise must be {shape} finite numbers')
        return cls(names, *arrays, intercept, threshold, info, pairwise)


def default_quality_path() -> Path:
    """Path of the quality model shipped inside the package."""
    return Path(str(resources.files('ropnet_core') / 'weights' / 'quality.json'))


def load_quality_model(path: str | os.PathLike[str] | None = None) -> QualityModel:
    """Read a quality model (:meth:`QualityModel.to_dict`'s JSON); None = the packaged one.

    Raises:
        CheckpointError: the file is missing, not JSON or not a quality model.
    """
    path = default_quality_path() if path is None else Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f'{path}: cannot read the quality model ({err})') from err
    return QualityModel.from_dict(data, str(path))


def fit_logistic(
    X: np.ndarray, y: np.ndarray, l2: float = 1.0, iters: int = 100
) -> tuple[np.ndarray, float]:
    """L2-regularised logistic regression by Newton's method (the intercept not penalised).

    Args:
        X: (M, F) standardised features.
        y: (M,) labels in {0, 1}.
        l2: the penalty on the squared coefficients (in units of one sample's log-loss).

    Returns:
        ``(coef (F,), intercept)``.
    """
    X = np.asarray(X, dtype=np.float64)
    A = np.concatenate([X, np.ones((X.shape[0], 1))], axis=1)
    y = np.asarray(y, dtype=np.float64)
    penalty = np.full(A.shape[1], float(l2))
    penalty[-1] = 0.0
    w = np.zeros(A.shape[1])
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(A @ w, -50.0, 50.0)))
        gradient = A.T @ (p - y) + penalty * w
        hessian = (A * (p * (1.0 - p))[:, None]).T @ A + np.diag(penalty + 1e-9)
        step = np.linalg.solve(hessian, gradient)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return w[:-1], float(w[-1])


def translation_tolerance(extent_m: float) -> float:
    """Largest translation error (m) within tolerance for a cloud of ``extent_m`` (m, the
    bounding-box diagonal): ``EXTENT_TOL * extent_m``, at most ``TRANSLATION_CAP_M``."""
    return min(EXTENT_TOL * float(extent_m), TRANSLATION_CAP_M)


def within_tolerance(T: np.ndarray, T_gt: np.ndarray, extent_m: float) -> bool:
    """Whether the (4, 4) estimate ``T`` is within tolerance of the truth ``T_gt`` (4, 4):
    rotation error <= ``ROTATION_TOL_DEG`` and translation error <=
    :func:`translation_tolerance` of ``extent_m``."""
    rotation = rotation_angle_deg(T, T_gt)
    translation = float(np.linalg.norm(np.asarray(T)[:3, 3] - np.asarray(T_gt)[:3, 3]))
    return rotation <= ROTATION_TOL_DEG and translation <= translation_tolerance(extent_m)
