"""Trajectories: TUM files, timestamp association, ATE and RPE, plots (ROS-free).

The metrics follow the definitions used by ``evo`` (Grupp, 2017) and the TUM RGB-D benchmark
(Sturm et al., 2012):

- absolute trajectory error (ATE): the estimate is aligned to the reference by the least-squares
  rigid (or similarity) transform of the positions (Umeyama, 1991); the error of each pose is the
  distance between its aligned position and the reference position;
- relative pose error (RPE) for the pair ``(i, i + delta)``:
  ``E = inv(inv(Q_i) Q_j) inv(P_i) P_j`` with ``P`` the estimate and ``Q`` the reference; the
  translation error is ``||t(E)||`` and the rotation error the angle of ``R(E)``.

Poses are ``T_world_body`` (4,4) float64: they map body points into the trajectory's world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ropnet_core.atomic import atomic_open
from ropnet_core.errors import DatasetError, InputError

__all__ = [
    'AbsoluteTrajectoryError',
    'ErrorStats',
    'RelativePoseError',
    'Trajectory',
    'absolute_trajectory_error',
    'associate',
    'plot_errors',
    'plot_trajectories',
    'read_tum',
    'relative_pose_error',
    'rotation_angle_deg',
    'umeyama_alignment',
    'write_tum',
]

TUM_HEADER = '# timestamp tx ty tz qx qy qz qw'


@dataclass(frozen=True)
class Trajectory:
    """Stamped poses.

    Attributes:
        stamps_ns: (N,) int64 timestamps (ns), strictly increasing.
        poses: (N,4,4) float64 ``T_world_body``.
    """

    stamps_ns: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps_ns, dtype=np.int64).reshape(-1)
        poses = np.asarray(self.poses, dtype=np.float64)
        if poses.shape != (len(stamps), 4, 4):
            raise InputError(f'Trajectory: poses must be ({len(stamps)}, 4, 4), got {poses.shape}')
        if not np.all(np.isfinite(poses)):
            raise InputError('Trajectory: poses must be finite')
        if np.any(np.diff(stamps) <= 0):
            raise InputError('Trajectory: stamps must be strictly increasing')
        object.__setattr__(self, 'stamps_ns', stamps)
        object.__setattr__(self, 'poses', poses)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def positions(self) -> np.ndarray:
        """(N,3) positions of the body in the world (m)."""
        return self.poses[:, :3, 3]

    def subset(self, indices: np.ndarray) -> Trajectory:
        """The poses at ``indices`` (M,) (increasing)."""
        return Trajectory(self.stamps_ns[indices], self.poses[indices])


# ---------------------------------------------------------------------------------------------
# TUM files
# ---------------------------------------------------------------------------------------------


def _format_stamp(stamp_ns: int) -> str:
    seconds, nanoseconds = divmod(int(stamp_ns), 1_000_000_000)
    return f'{seconds}.{nanoseconds:09d}'


def write_tum(path: str | Path, trajectory: Trajectory) -> None:
    """Write ``timestamp tx ty tz qx qy qz qw`` lines (s, m, unit quaternion with w >= 0).

    Timestamps are written with nine decimals, so a round trip keeps the nanoseconds.
    """
    path = Path(path)
    quats = (
        Rotation.from_matrix(trajectory.poses[:, :3, :3]).as_quat(canonical=True)
        if len(trajectory)
        else np.zeros((0, 4))
    )
    lines = [TUM_HEADER]
    for stamp, pose, quat in zip(trajectory.stamps_ns, trajectory.poses, quats):
        values = ' '.join(f'{v:.9f}' for v in (*pose[:3, 3], *quat))
        lines.append(f'{_format_stamp(stamp)} {values}')
    # Atomic: a full disk or a crash leaves the previous file (or none), never half a trajectory.
    with atomic_open(path, 'w') as handle:
        handle.write('\n'.join(lines) + '\n')


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory file; ``#`` comments and blank lines are skipped.

    Raises:
        DatasetError: the file is missing or a line is not eight numbers with a non-zero
            quaternion, or the stamps do not increase.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as err:
        raise DatasetError(f'cannot read TUM trajectory {path}: {err}') from err
    stamps: list[int] = []
    values: list[list[float]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith('#'):
            continue
        tokens = line.replace(',', ' ').split()
        try:
            if len(tokens) != 8:
                raise ValueError(f'expected 8 columns, got {len(tokens)}')
            stamps.append(int(Decimal(tokens[0]).scaleb(9).to_integral_value()))
            row = [float(token) for token in tokens[1:]]
        except (ValueError, InvalidOperation) as err:
            raise DatasetError(f'{path}:{number}: not a TUM pose line ({err}): {line!r}') from err
        if not all(math.isfinite(v) for v in row) or np.linalg.norm(row[3:]) < 1e-12:
            raise DatasetError(f'{path}:{number}: non-finite value or zero quaternion: {line!r}')
        values.append(row)
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    if values:
        array = np.asarray(values)
        poses[:, :3, 3] = array[:, :3]
        poses[:, :3, :3] = Rotation.from_quat(array[:, 3:]).as_matrix()
    try:
        return Trajectory(np.asarray(stamps, dtype=np.int64), poses)
    except InputError as err:
        raise DatasetError(f'{path}: {err}') from err


# ---------------------------------------------------------------------------------------------
# Association and alignment
# ---------------------------------------------------------------------------------------------


def associate(
    estimate: Trajectory, reference: Trajectory, max_difference_ns: int = 10_000_000
) -> tuple[np.ndarray, np.ndarray]:
    """Pair each estimated pose with the reference pose nearest in time.

    Each reference pose is used at most once (the nearest estimate keeps it); pairs further apart
    than ``max_difference_ns`` are dropped.

    Args:
        estimate: the estimated trajectory.
        reference: the ground truth.
        max_difference_ns: largest accepted stamp difference (ns), 10 ms by default like evo.

    Returns:
        ``(index_estimate, index_reference)``: (M,) int64 each, increasing.
    """
    if len(estimate) == 0 or len(reference) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ref_stamps = reference.stamps_ns
    right = np.clip(np.searchsorted(ref_stamps, estimate.stamps_ns), 0, len(ref_stamps) - 1)
    left = np.clip(right - 1, 0, len(ref_stamps) - 1)
    pick_left = np.abs(ref_stamps[left] - estimate.stamps_ns) <= np.abs(
        ref_stamps[right] - estimate.stamps_ns
    )
    nearest = np.where(pick_left, left, right)
    gap = np.abs(ref_stamps[nearest] - estimate.stamps_ns)
    best_for_reference: dict[int, int] = {}
    for index in np.flatnonzero(gap <= max_difference_ns):
        ref_index = int(nearest[index])
        held = best_for_reference.get(ref_index)
        if held is None or gap[index] < gap[held]:
            best_for_reference[ref_index] = int(index)
    index_estimate = np.asarray(sorted(best_for_reference.values()), dtype=np.int64)
    return index_estimate, nearest[index_estimate].astype(np.int64)


def umeyama_alignment(
    source: np.ndarray, target: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``s, R, t`` minimising ``sum ||target_i - (s R source_i + t)||^2``.

    Args:
        source: (N,3) points (m).
        target: (N,3) corresponding points (m).
        with_scale: also estimate the scale ``s`` (similarity); otherwise ``s = 1`` (rigid).

    Returns:
        ``(R (3,3), t (3,), s)``; ``det R = +1``.

    Raises:
        InputError: shapes differ or there are no points.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3 or not len(source):
        raise InputError(
            f'umeyama_alignment: need two (N, 3) arrays, N >= 1; got {source.shape}, '
            f'{target.shape}'
        )
    mean_source, mean_target = source.mean(axis=0), target.mean(axis=0)
    centred_source, centred_target = source - mean_source, target - mean_target
    covariance = centred_target.T @ centred_source / len(source)
    u, singular, vt = np.linalg.svd(covariance)
    signs = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        signs[2] = -1.0
    rotation = (u * signs) @ vt
    scale = 1.0
    if with_scale:
        variance = np.mean(np.sum(centred_source**2, axis=1))
        if variance <= 0:
            raise InputError('umeyama_alignment: the source points coincide; no scale')
        scale = float(np.sum(singular * signs) / variance)
    translation = mean_target - scale * rotation @ mean_source
    return rotation, translation, scale


def rotation_angle_deg(rotations: np.ndarray) -> np.ndarray:
    """Angle (deg) of each rotation (...,3,3), robust near 0 and 180 deg."""
    rotations = np.asarray(rotations, dtype=np.float64)
    cos = 0.5 * (np.trace(rotations, axis1=-2, axis2=-1) - 1.0)
    skew = rotations - np.swapaxes(rotations, -1, -2)
    sin = 0.5 * np.linalg.norm(
        np.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], axis=-1), axis=-1
    )
    return np.degrees(np.arctan2(sin, cos))


# ---------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ErrorStats:
    """Summary of a set of errors (same unit as the errors); NaN when there are none."""

    rmse: float
    mean: float
    median: float
    std: float
    max: float
    count: int

    @classmethod
    def of(cls, errors: np.ndarray) -> ErrorStats:
        """Statistics of ``errors`` (M,)."""
        errors = np.asarray(errors, dtype=np.float64)
        if not len(errors):
            nan = float('nan')
            return cls(nan, nan, nan, nan, nan, 0)
        return cls(
            rmse=float(np.sqrt(np.mean(errors**2))),
            mean=float(np.mean(errors)),
            median=float(np.median(errors)),
            std=float(np.std(errors)),
            max=float(np.max(errors)),
            count=len(errors),
        )


@dataclass(frozen=True)
class AbsoluteTrajectoryError:
    """ATE of an estimate against a reference (translation part, like ``evo_ape -a``).

    Attributes:
        stamps_ns: (M,) stamps of the compared poses (the estimate's).
        errors_m: (M,) position error of each aligned pose (m).
        stats: statistics of ``errors_m`` (m).
        T_reference_estimate: (4,4) alignment applied to the estimate (rotation scaled by
            ``scale``); identity when no alignment was asked for.
        scale: similarity scale (1 for rigid alignment).
        aligned: the estimate after alignment, in the reference's world frame.
    """

    stamps_ns: np.ndarray
    errors_m: np.ndarray
    stats: ErrorStats
    T_reference_estimate: np.ndarray
    scale: float
    aligned: Trajectory


@dataclass(frozen=True)
class RelativePoseError:
    """RPE per pose pair ``(i, i + delta)``.

    Attributes:
        stamps_ns: (M,) stamp of the later pose of each pair.
        translation_errors_m: (M,) ``||t(E)||`` (m).
        rotation_errors_deg: (M,) angle of ``R(E)`` (deg).
        translation: statistics of the translation errors (m).
        rotation: statistics of the rotation errors (deg).
        delta: pair spacing (poses).
    """

    stamps_ns: np.ndarray
    translation_errors_m: np.ndarray
    rotation_errors_deg: np.ndarray
    translation: ErrorStats
    rotation: ErrorStats
    delta: int


def _check_synchronised(estimate: Trajectory, reference: Trajectory, name: str) -> None:
    if len(estimate) != len(reference):
        raise InputError(
            f'{name}: the trajectories must be associated first (same length); got '
            f'{len(estimate)} and {len(reference)} poses'
        )


def absolute_trajectory_error(
    estimate: Trajectory, reference: Trajectory, align: bool = True, with_scale: bool = False
) -> AbsoluteTrajectoryError:
    """ATE (translation) of an associated estimate (pose ``i`` of each is the same instant).

    Args:
        estimate: estimated trajectory, any world frame.
        reference: ground truth, same length as ``estimate``.
        align: align the estimate's positions to the reference's first (Umeyama); otherwise both
            are taken to share a world frame.
        with_scale: similarity instead of rigid alignment (monocular setups).

    Raises:
        InputError: lengths differ, or alignment is asked for with no poses.
    """
    _check_synchronised(estimate, reference, 'absolute_trajectory_error')
    T_align = np.eye(4)
    scale = 1.0
    if align:
        rotation, translation, scale = umeyama_alignment(
            estimate.positions, reference.positions, with_scale
        )
        T_align[:3, :3], T_align[:3, 3] = scale * rotation, translation
    aligned_poses = T_align @ estimate.poses
    if scale != 1.0:
        # Keep the aligned poses rigid: only the positions are scaled.
        aligned_poses[:, :3, :3] /= scale
    errors = np.linalg.norm(aligned_poses[:, :3, 3] - reference.positions, axis=1)
    return AbsoluteTrajectoryError(
        stamps_ns=estimate.stamps_ns,
        errors_m=errors,
        stats=ErrorStats.of(errors),
        T_reference_estimate=T_align,
        scale=scale,
        aligned=Trajectory(estimate.stamps_ns, aligned_poses),
    )


def relative_pose_error(
    estimate: Trajectory, reference: Trajectory, delta: int = 1
) -> RelativePoseError:
    """RPE of an associated estimate over pairs ``(i, i + delta)``; no alignment needed.

    Raises:
        InputError: lengths differ or ``delta < 1``.
    """
    _check_synchronised(estimate, reference, 'relative_pose_error')
    if delta < 1:
        raise InputError(f'relative_pose_error: delta must be >= 1, got {delta}')
    first, second = np.arange(len(estimate) - delta), np.arange(delta, len(estimate))
    if len(first) > 0:
        motion_estimate = np.linalg.inv(estimate.poses[first]) @ estimate.poses[second]
        motion_reference = np.linalg.inv(reference.poses[first]) @ reference.poses[second]
        error = np.linalg.inv(motion_reference) @ motion_estimate
    else:
        error = np.zeros((0, 4, 4))
    translation_errors = np.linalg.norm(error[:, :3, 3], axis=1)
    rotation_errors = rotation_angle_deg(error[:, :3, :3])
    return RelativePoseError(
        stamps_ns=estimate.stamps_ns[second],
        translation_errors_m=translation_errors,
        rotation_errors_deg=rotation_errors,
        translation=ErrorStats.of(translation_errors),
        rotation=ErrorStats.of(rotation_errors),
        delta=delta,
    )


# ---------------------------------------------------------------------------------------------
# Plots (matplotlib's Agg canvas directly: no pyplot state, no display needed)
# ---------------------------------------------------------------------------------------------


def plot_trajectories(
    path: str | Path, estimate: Trajectory, reference: Trajectory | None, title: str = ''
) -> None:
    """PNG of the trajectories seen from above (x-y) and from the side (x-z).

    Args:
        path: output PNG.
        estimate: the estimate, already aligned to the reference when there is one.
        reference: the ground truth, or ``None``.
        title: figure title.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(11, 5), layout='constrained')
    FigureCanvasAgg(figure)
    for axes, (u, v), label in zip(figure.subplots(1, 2), ((0, 1), (0, 2)), ('top', 'side')):
        if reference is not None:
            axes.plot(
                reference.positions[:, u],
                reference.positions[:, v],
                'k-',
                lw=1.5,
                label='ground truth',
            )
        axes.plot(
            estimate.positions[:, u],
            estimate.positions[:, v],
            'C0.-',
            lw=1,
            ms=3,
            label='estimate',
        )
        axes.set_xlabel(f'{"xyz"[u]} (m)')
        axes.set_ylabel(f'{"xyz"[v]} (m)')
        axes.set_aspect('equal', adjustable='datalim')
        axes.set_title(f'{label} view')
        axes.grid(alpha=0.3)
        axes.legend(loc='best', fontsize='small')
    if title:
        figure.suptitle(title)
    figure.savefig(Path(path), dpi=100)


def plot_errors(
    path: str | Path, ate: AbsoluteTrajectoryError, rpe: RelativePoseError, title: str = ''
) -> None:
    """PNG of the per-frame ATE and the per-pair RPE (translation, rotation) against time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(10, 8), layout='constrained')
    FigureCanvasAgg(figure)
    origin_ns = min([*ate.stamps_ns[:1], *rpe.stamps_ns[:1]], default=0)
    rows = (
        (ate.stamps_ns, ate.errors_m, 'ATE (m)', ate.stats),
        (
            rpe.stamps_ns,
            rpe.translation_errors_m,
            f'RPE translation (m), delta {rpe.delta}',
            rpe.translation,
        ),
        (
            rpe.stamps_ns,
            rpe.rotation_errors_deg,
            f'RPE rotation (deg), delta {rpe.delta}',
            rpe.rotation,
        ),
    )
    for axes, (stamps, errors, label, stats) in zip(figure.subplots(3, 1, sharex=True), rows):
        axes.plot((stamps - origin_ns) * 1e-9, errors, 'C3.-', lw=1, ms=3)
        axes.set_ylabel(label)
        axes.set_title(
            f'rmse {stats.rmse:.4g}, median {stats.median:.4g}, max {stats.max:.4g}',
            fontsize='small',
        )
        axes.grid(alpha=0.3)
    axes.set_xlabel('time since the first frame (s)')
    if title:
        figure.suptitle(title)
    figure.savefig(Path(path), dpi=100)
