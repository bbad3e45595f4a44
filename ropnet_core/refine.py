"""Refinement of a coarse registration: point-to-plane ICP (Gauss-Newton) and alignment quality.

Correspondences come from a scipy ``cKDTree`` over the target (built once per prepared cloud;
large queries use all cores), gated coarse to fine: at a wide gate (to converge from a rough
start) until the steps converge or half the iterations are spent, then at a tight one (to ignore
what does not overlap). Each iteration linearises the rotation about the centroid of the matched
target points (small-angle), weights residuals with Huber, solves the 6x6 normal equations
(optionally Levenberg-Marquardt damped) and applies the exact rotation of the step, so the
estimate stays a rigid motion. The same 6x6 system, at the returned estimate, is the information
matrix that tells how well the matched geometry constrains each degree of freedom.

With source normals the objective is the symmetric one (Rusinkiewicz, 2019): each residual is
measured along the mean of the target normal and the moved source normal, which cancels the
first-order curvature bias of sparse samples of curved surfaces (the plane at ``q_j`` lies
outside a convex surface everywhere but at ``q_j``). On held-out procedural pairs started at the
ground truth it drifts less (median 0.41 deg against 0.48 deg, asymmetric shapes;
``benchmarks/bench_refine_pairs.py``).

The damping (``step_damping``) adds this fraction of the largest eigenvalue of each step's 6x6
system to its diagonal. A direction of eigenvalue ``lam`` then moves by
``lam / (lam + step_damping * lam_max)`` of its Gauss-Newton step per iteration: the directions
the geometry constrains converge in a few steps, while one it hardly constrains (the turn about
the axis of a surface of revolution, the slide along a tube) stays near the start instead of
following the noise. 0 = plain Gauss-Newton.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ropnet_core.errors import InputError
from ropnet_core.icp_quality import (
    _MIN_CORRESPONDENCES,
    _information,
    _plane_system,
    _quality,
    alignment_quality,
    condition_ratio,
    point_to_plane_information,
)
from ropnet_core.icp_starts import (
    perturbed_starts,
    principal_axes,
    rotations_from_vectors,
    turned_starts,
)
from ropnet_core.preprocess import query_workers

__all__ = [
    'ICPResult',
    'alignment_quality',
    'condition_ratio',
    'multi_start_icp',
    'perturbed_starts',
    'point_to_plane_icp',
    'point_to_plane_information',
    'principal_axes',
    'rotation_from_vector',
    'rotations_from_vectors',
    'turned_starts',
]


@dataclass(frozen=True)
class ICPResult:
    """Outcome of :func:`point_to_plane_icp`.

    Attributes:
        T_target_source: (4, 4) float64 refined transform.
        fitness: fraction of source points within ``fitness_dist`` of the target after it.
        inlier_rmse: RMS point-to-point distance of those inliers (same unit as the points);
            ``inf`` when there are none.
        initial_fitness: the same fraction at the starting transform.
        initial_rmse: the same RMSE at the starting transform.
        num_iters: Gauss-Newton steps taken.
        converged: the last step was below the tolerances.
        information: (6, 6) float64 Huber-weighted point-to-plane information matrix
            ``J^T W J / sum(W)`` at the returned transform, over the correspondences within the
            final gate (rotation about their centroid, scaled by the RMS arm: no unit); zeros
            when fewer than six matched.
    """

    T_target_source: np.ndarray
    fitness: float
    inlier_rmse: float
    initial_fitness: float
    initial_rmse: float
    num_iters: int
    converged: bool
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))

    @property
    def condition_ratio(self) -> float:
        """:func:`condition_ratio` of :attr:`information`."""
        return condition_ratio(self.information)


def rotation_from_vector(omega: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the rotation vector ``omega`` (rad), by Rodrigues' formula."""
    return rotations_from_vectors(np.asarray(omega, dtype=np.float64)[None])[0]


def _check_damping(step_damping: float) -> None:
    if not (np.isfinite(step_damping) and step_damping >= 0.0):
        raise InputError(f'step_damping must be finite and >= 0, got {step_damping}')


def _symmetric_normals(target_normals: np.ndarray, source_normals: np.ndarray) -> np.ndarray:
    """(K, 3) unit mean of matched target and (moved) source normals, the source one flipped
    to the target's side; the target normal where the two cancel."""
    sign = np.where(np.einsum('ij,ij->i', target_normals, source_normals) < 0.0, -1.0, 1.0)
    total = target_normals + sign[:, None] * source_normals
    length = np.linalg.norm(total, axis=1, keepdims=True)
    return np.where(length > 1e-6, total / np.maximum(length, 1e-12), target_normals)


def _checked_clouds(
    source: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    source_normals: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The ICP inputs as float64 arrays, their shapes checked.

    Raises:
        InputError: a cloud is not (N, 3) or a normal array does not match its cloud.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    target_normals = np.asarray(target_normals, dtype=np.float64)
    if source.ndim != 2 or source.shape[1] != 3 or target.ndim != 2 or target.shape[1] != 3:
        raise InputError(f'source and target must be (N, 3), got {source.shape}, {target.shape}')
    if target_normals.shape != target.shape:
        raise InputError(
            f'target_normals must match target {target.shape}, got {target_normals.shape}'
        )
    if source_normals is not None:
        source_normals = np.asarray(source_normals, dtype=np.float64)
        if source_normals.shape != source.shape:
            raise InputError(
                f'source_normals must match source {source.shape}, got {source_normals.shape}'
            )
    return source, target, target_normals, source_normals


def _plane_step(
    p: np.ndarray, q: np.ndarray, n: np.ndarray, delta: float, step_damping: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One (damped) Gauss-Newton step of the point-to-plane system of (K, 3) correspondences.

    Returns:
        The step (4, 4), applied on the left; its rotation vector (3,) (rad) and its
        translation (3,) about the centre of the target points.
    """
    A, b, centre, spread = _plane_system(p, q, n, delta)
    if step_damping > 0:
        A = A + step_damping * float(np.linalg.eigvalsh(A)[-1]) * np.eye(6)
    # lstsq: a degenerate direction (a single plane, a corridor) gets no update.
    x = np.linalg.lstsq(A, -b, rcond=1e-10)[0]
    omega = x[:3] / spread
    tau = x[3:]
    R_step = rotation_from_vector(omega)
    step = np.eye(4)
    step[:3, :3] = R_step
    step[:3, 3] = centre + tau - R_step @ centre
    return step, omega, tau


def _checked_start(
    T_init: np.ndarray, max_corr_dist: float, fitness_dist: float, final_corr_dist: float | None
) -> tuple[np.ndarray, float]:
    """A (4, 4) float64 copy of ``T_init`` and the final gate (m), both checked (InputError)."""
    T = np.array(T_init, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError('T_init must be a finite (4, 4) matrix')
    final_gate = max_corr_dist if final_corr_dist is None else final_corr_dist
    if not (max_corr_dist > 0 and fitness_dist > 0 and final_gate > 0):
        raise InputError('max_corr_dist, final_corr_dist and fitness_dist must be positive')
    return T, final_gate


@dataclass(frozen=True)
class _Schedule:
    """The checked options of one :func:`point_to_plane_icp` run: gates, stops and step.

    Attributes:
        first_gate: correspondence gate of the first stage (m).
        final_gate: gate of the second stage (m); ``first_gate`` for a single stage.
        fitness_dist: inlier distance of the fitness and RMSE (m).
        max_iters: most Gauss-Newton steps of both stages together.
        huber_delta: Huber threshold on the plane residual (m); None = a third of the gate.
        rotation_tol_rad: a step rotating less than this ...
        translation_tol: ... and translating less than this (m) has converged.
        step_damping: Levenberg-Marquardt damping of each step (see the module docstring).
    """

    first_gate: float
    final_gate: float
    fitness_dist: float
    max_iters: int
    huber_delta: float | None
    rotation_tol_rad: float
    translation_tol: float
    step_damping: float

    def stage(self, it: int, gate: float, converged: bool) -> tuple[float, bool]:
        """The gate of pass ``it`` and whether the estimate still counts as converged.

        The second stage starts once the first converged or spent half the iterations, not
        converged yet: it takes at least one step.
        """
        if gate != self.final_gate and (converged or 2 * it >= self.max_iters):
            return self.final_gate, False
        return gate, converged

    def huber(self, gate: float) -> float:
        """The Huber threshold (m) of the residuals gated at ``gate`` (m)."""
        return gate / 3.0 if self.huber_delta is None else self.huber_delta

    def converged(self, omega: np.ndarray, tau: np.ndarray) -> bool:
        """A step of rotation vector ``omega`` (3,) (rad) and translation ``tau`` (3,) is small."""
        return (
            float(np.linalg.norm(omega)) < self.rotation_tol_rad
            and float(np.linalg.norm(tau)) < self.translation_tol
        )


def _moved_nearest(
    source: np.ndarray, T: np.ndarray, tree: cKDTree, bound: float, workers: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) ``source`` moved by the (4, 4) ``T`` and its nearest target points.

    Returns:
        ``(moved (N, 3), dist (N,), idx (N,))``; beyond ``bound`` the distance is ``inf`` and
        the index the number of target points.
    """
    moved = source @ T[:3, :3].T + T[:3, 3]
    dist, idx = tree.query(moved, k=1, distance_upper_bound=bound, workers=workers)
    return moved, dist, idx


def _gauss_newton(
    source: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    source_normals: np.ndarray | None,
    target_tree: cKDTree | None,
    T: np.ndarray,
    schedule: _Schedule,
) -> ICPResult:
    """The Gauss-Newton passes of :func:`point_to_plane_icp` from the checked start ``T``.

    Arrays as in :func:`point_to_plane_icp`: ``source`` (N, 3), ``target`` and
    ``target_normals`` (M, 3), ``source_normals`` (N, 3) or None, ``T`` (4, 4); the k-d tree
    over ``target`` is built here when ``target_tree`` is None.
    """
    tree = cKDTree(target) if target_tree is None else target_tree
    workers = query_workers(source.shape[0])
    gate = schedule.first_gate
    initial = (0.0, float('inf'))
    quality = initial
    information = np.zeros((6, 6))
    converged = False
    steps = 0
    # One nearest-neighbour query per pass serves both the step and the quality at the current
    # estimate; the last pass only measures (quality and information).
    for it in range(schedule.max_iters + 1):
        gate, converged = schedule.stage(it, gate, converged)
        moved, dist, idx = _moved_nearest(
            source, T, tree, max(gate, schedule.fitness_dist), workers
        )
        quality = _quality(dist, schedule.fitness_dist) if source.shape[0] else initial
        if it == 0:
            initial = quality
        matched = dist <= gate
        p, q, n = moved[matched], target[idx[matched]], target_normals[idx[matched]]
        delta = schedule.huber(gate)
        if converged or it == schedule.max_iters or p.shape[0] < _MIN_CORRESPONDENCES:
            information = _information(p, q, n, delta)
            break
        if source_normals is not None:
            n = _symmetric_normals(n, source_normals[matched] @ T[:3, :3].T)
        step, omega, tau = _plane_step(p, q, n, delta, schedule.step_damping)
        T = step @ T
        steps += 1
        converged = schedule.converged(omega, tau)
    return ICPResult(
        T_target_source=T,
        fitness=quality[0],
        inlier_rmse=quality[1],
        initial_fitness=initial[0],
        initial_rmse=initial[1],
        num_iters=steps,
        converged=converged,
        information=information,
    )


def point_to_plane_icp(
    source: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    T_init: np.ndarray,
    *,
    max_corr_dist: float,
    fitness_dist: float,
    final_corr_dist: float | None = None,
    max_iters: int = 10,
    huber_delta: float | None = None,
    target_tree: cKDTree | None = None,
    rotation_tol_rad: float = 1e-4,
    translation_tol: float | None = None,
    source_normals: np.ndarray | None = None,
    step_damping: float = 0.0,
) -> ICPResult:
    """Point-to-plane ICP from ``T_init``: minimise ``sum rho(n_j . (R p_i + t - q_j))``.

    Coarse to fine, optionally symmetric and damped, as the module docstring describes.

    Args:
        source: (N, 3) source points (m).
        target: (M, 3) target points (m).
        target_normals: (M, 3) unit normals of ``target``.
        T_init: (4, 4) starting estimate of ``T_target_source``.
        max_corr_dist: gate of the first stage (m): farther nearest neighbours do not match.
        fitness_dist: inlier distance of the reported fitness and RMSE (m).
        final_corr_dist: gate of the second stage (m); None = one stage at ``max_corr_dist``.
        max_iters: most Gauss-Newton steps of both stages together.
        huber_delta: Huber threshold on the plane residual (m); None = a third of the gate.
        target_tree: k-d tree over ``target`` (built here when None).
        rotation_tol_rad: convergence when the step rotates less than this ...
        translation_tol: ... and translates less than this (m); None = 1e-3 of the final gate.
        source_normals: (N, 3) unit normals of ``source``: the symmetric objective; None =
            point-to-plane. The information matrix uses the target normals either way.
        step_damping: Levenberg-Marquardt damping, a fraction of the largest eigenvalue.

    Returns:
        :class:`ICPResult`; fitness and RMSE are measured at the returned transform.

    Raises:
        InputError: inconsistent shapes, a non-finite ``T_init`` or a bad distance or damping.
    """
    source, target, target_normals, source_normals = _checked_clouds(
        source, target, target_normals, source_normals
    )
    T, final_gate = _checked_start(T_init, max_corr_dist, fitness_dist, final_corr_dist)
    _check_damping(step_damping)
    schedule = _Schedule(
        first_gate=max_corr_dist,
        final_gate=final_gate,
        fitness_dist=fitness_dist,
        max_iters=max_iters,
        huber_delta=huber_delta,
        rotation_tol_rad=rotation_tol_rad,
        translation_tol=1e-3 * final_gate if translation_tol is None else translation_tol,
        step_damping=step_damping,
    )
    return _gauss_newton(source, target, target_normals, source_normals, target_tree, T, schedule)


def _checked_starts(
    starts: np.ndarray, max_corr_dist: float, fitness_dist: float, step_damping: float
) -> np.ndarray:
    """(H, 4, 4) float64 copy of ``starts``, checked with the distances and the damping.

    Raises:
        InputError: a non-finite start or one of the wrong shape, a non-positive distance or a
            negative damping.
    """
    T = np.array(starts, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.isfinite(T).all():
        raise InputError(f'starts must be finite (H, 4, 4), got shape {T.shape}')
    if not (max_corr_dist > 0 and fitness_dist > 0):
        raise InputError('max_corr_dist and fitness_dist must be positive')
    _check_damping(step_damping)
    return T


def _batched_nearest(
    source: np.ndarray, T: np.ndarray, tree: cKDTree, bound: float, workers: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) ``source`` moved by each of the (H, 4, 4) ``T`` and its nearest target points.

    One k-d tree query of all ``H * N`` points.

    Returns:
        ``(moved (H, N, 3), dist (H, N), idx (H, N))``; beyond ``bound`` the distance is
        ``inf`` and the index the number of target points.
    """
    H, N = T.shape[0], source.shape[0]
    moved = source @ T[:, :3, :3].transpose(0, 2, 1) + T[:, None, :3, 3]
    dist, idx = tree.query(moved.reshape(-1, 3), k=1, distance_upper_bound=bound, workers=workers)
    return moved, dist.reshape(H, N), idx.reshape(H, N)


def _batched_symmetric_normals(
    target_normals: np.ndarray, source_normals: np.ndarray, R: np.ndarray
) -> np.ndarray:
    """(H, N, 3) :func:`_symmetric_normals` of the matched target normals (H, N, 3) and the
    (N, 3) source normals turned by each of the (H, 3, 3) rotations ``R``."""
    H, N = target_normals.shape[:2]
    turned = source_normals @ R.transpose(0, 2, 1)
    return _symmetric_normals(target_normals.reshape(-1, 3), turned.reshape(-1, 3)).reshape(
        H, N, 3
    )


def multi_start_icp(
    source: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    starts: np.ndarray,
    *,
    max_corr_dist: float,
    fitness_dist: float,
    max_iters: int = 8,
    target_tree: cKDTree | None = None,
    source_normals: np.ndarray | None = None,
    step_damping: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point-to-plane ICP from several starts at once; the qualities tell which basin is right.

    All starts step together: one k-d tree query of ``H * N`` points and one batch of 6x6
    systems per iteration, so H starts cost far less than H calls of
    :func:`point_to_plane_icp`. One gate (``max_corr_dist``) and a fixed number of steps: this
    finds the basin; :func:`point_to_plane_icp` from the best start then converges in it.

    Args:
        source: (N, 3) source points (m), e.g. a few hundred of them.
        target: (M, 3) target points (m).
        target_normals: (M, 3) unit normals of ``target``.
        starts: (H, 4, 4) starting estimates of ``T_target_source``.
        max_corr_dist: farther nearest neighbours are no correspondence (m).
        fitness_dist: inlier distance of the returned fitness and RMSE (m).
        max_iters: Gauss-Newton steps of every start.
        target_tree: k-d tree over ``target`` (built here when None).
        source_normals: (N, 3) unit source normals: the symmetric objective (see
            :func:`point_to_plane_icp`); None = point-to-plane.
        step_damping: as for :func:`point_to_plane_icp`.

    Returns:
        ``(T (H, 4, 4), fitness (H,), rmse (H,))``, in the order of ``starts``; ``rmse`` is
        ``inf`` for a start without inliers.

    Raises:
        InputError: inconsistent shapes, a non-finite start or a non-positive distance.
    """
    source, target, target_normals, source_normals = _checked_clouds(
        source, target, target_normals, source_normals
    )
    T = _checked_starts(starts, max_corr_dist, fitness_dist, step_damping)
    tree = cKDTree(target) if target_tree is None else target_tree
    bound = max(max_corr_dist, fitness_dist)
    workers = query_workers(T.shape[0] * source.shape[0])
    for it in range(max_iters + 1):
        moved, dist, idx = _batched_nearest(source, T, tree, bound, workers)
        if it == max_iters or source.shape[0] == 0:
            break
        matched = dist <= max_corr_dist  # (H, N)
        safe = np.where(matched, idx, 0)
        q, n = target[safe], target_normals[safe]  # (H, N, 3)
        if source_normals is not None:
            n = _batched_symmetric_normals(n, source_normals, T[:, :3, :3])
        T = _batched_plane_step(moved, q, n, matched, max_corr_dist / 3.0, step_damping) @ T
    fitness, rmse = _qualities(dist, fitness_dist)
    return T, fitness, rmse


def _batched_plane_step(
    moved: np.ndarray,
    q: np.ndarray,
    n: np.ndarray,
    matched: np.ndarray,
    delta: float,
    step_damping: float,
) -> np.ndarray:
    """(H, 4, 4) damped Gauss-Newton steps of H point-to-plane systems at once.

    Args:
        moved: (H, N, 3) source points moved by each start.
        q: (H, N, 3) their nearest target points; n: (H, N, 3) the normals of the residuals.
        matched: (H, N) bool, the correspondences within the gate.
        delta: Huber threshold on the plane residual (m).
        step_damping: as for :func:`point_to_plane_icp`.
    """
    H = moved.shape[0]
    residual = ((moved - q) * n).sum(axis=2)
    abs_r = np.abs(residual)
    weight = np.where(abs_r <= delta, 1.0, delta / np.maximum(abs_r, 1e-300)) * matched
    count = matched.sum(axis=1)
    mask = matched.astype(np.float64)[:, None, :]  # (H, 1, N)
    centre = (mask @ q)[:, 0] / np.maximum(count, 1)[:, None]
    arm = moved - centre[:, None, :]
    spread = np.sqrt((mask[:, 0] * (arm * arm).sum(axis=2)).sum(axis=1) / np.maximum(count, 1))
    spread = np.where(spread > 0, spread, 1.0)
    J = np.concatenate([np.cross(arm, n) / spread[:, None, None], n], axis=2)  # (H, N, 6)
    Jw = J * weight[..., None]
    A = Jw.transpose(0, 2, 1) @ J
    b = (Jw.transpose(0, 2, 1) @ residual[..., None])[..., 0]
    # A little damping stands in for lstsq's zero step along an unconstrained direction.
    damping = 1e-9 * np.trace(A, axis1=1, axis2=2) + 1e-300
    if step_damping > 0:
        damping = np.maximum(step_damping * np.linalg.eigvalsh(A)[:, -1], damping)
    x = -np.linalg.solve(A + damping[:, None, None] * np.eye(6), b[..., None])[..., 0]
    x[count < _MIN_CORRESPONDENCES] = 0.0
    R_step = rotations_from_vectors(x[:, :3] / spread[:, None])
    step = np.repeat(np.eye(4)[None], H, axis=0)
    step[:, :3, :3] = R_step
    step[:, :3, 3] = centre + x[:, 3:] - (R_step @ centre[..., None])[..., 0]
    return step


def _qualities(dist: np.ndarray, fitness_dist: float) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise :func:`_quality` of (H, N) distances: ((H,) fitness, (H,) inlier RMSE)."""
    inliers = dist <= fitness_dist
    hits = inliers.sum(axis=1)
    squared = np.where(inliers, dist, 0.0) ** 2
    rmse = np.where(hits > 0, np.sqrt(squared.sum(axis=1) / np.maximum(hits, 1)), np.inf)
    return hits / max(dist.shape[1], 1), rmse
