"""Motion compensation (deskewing) of a scan whose points were measured at different instants.

A spinning LiDAR measures a sweep over its period (about 100 ms at 10 Hz); when it moves, each
point is expressed in the sensor frame of its own instant. With the sensor's motion between two
stamps known (the last registration, ``T_prev_current`` over ``dt_s``) and assumed constant over
the sweep, the frame at time ``tau`` after the stamp is, in the frame of the stamp::

    T_stamp_tau = exp((tau / dt_s) * log(T_prev_current))

(a constant body twist on SE(3)), and a point measured at ``tau`` is moved to the stamp's frame
by ``p_stamp = T_stamp_tau @ p_tau``. Times before the stamp (negative ``tau``) extrapolate the
motion backwards the same way.

Which motion: a sweep stamped at its start lasts until the next stamp, so its own motion is not
known yet when it is registered; the last registrations predict it. Deskewing with the last one
alone feeds each estimate's error into the next frame's correction with a gain of about one
(half the skew error shows up in the next relative motion, twice over): a marginally stable loop
that oscillates and grows on real registrars. :func:`mean_motion` of the last two motions (the
mean body velocity) damps it and still cancels a steady acceleration, the skew that matters in
frame-to-frame registration (a constant velocity skews consecutive sweeps alike).

Per-point time fields of common drivers (:data:`TIME_FIELDS`): ``t`` (Ouster, uint32 ns since
the stamp), ``time`` (Velodyne, float32 s relative to the stamp), ``timestamp`` (Hesai, float64 s
since the epoch), ``offset_time`` (Livox, uint32 ns since the stamp).

numpy and scipy only.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ropnet_core.errors import InputError

__all__ = [
    'MAX_SWEEP_S',
    'TIME_BASES',
    'TIME_FIELDS',
    'TIME_UNITS',
    'TimeField',
    'deskew_points',
    'guess_time_field',
    'interpolate_motion',
    'mean_motion',
    'point_times_s',
    'se3_exp',
    'se3_log',
]

TIME_UNITS: dict[str, float] = {'s': 1.0, 'ms': 1e-3, 'us': 1e-6, 'ns': 1e-9}
"""Unit name -> seconds per unit."""
TIME_BASES = ('relative', 'absolute')
"""``relative``: time since the cloud's stamp; ``absolute``: time since the epoch."""
MAX_SWEEP_S = 1.0
"""Point times farther than this from the stamp (s) mean a wrong unit or base: not deskewed."""


@dataclass(frozen=True)
class TimeField:
    """Where a cloud holds its per-point times.

    Attributes:
        name: field name.
        unit: one of :data:`TIME_UNITS`.
        base: one of :data:`TIME_BASES`.
    """

    name: str
    unit: str
    base: str

    def __post_init__(self) -> None:
        if self.unit not in TIME_UNITS:
            raise InputError(f'time unit must be one of {list(TIME_UNITS)}, got {self.unit!r}')
        if self.base not in TIME_BASES:
            raise InputError(f'time base must be one of {list(TIME_BASES)}, got {self.base!r}')


TIME_FIELDS: tuple[TimeField, ...] = (
    TimeField('t', 'ns', 'relative'),
    TimeField('time', 's', 'relative'),
    TimeField('timestamp', 's', 'absolute'),
    TimeField('offset_time', 'ns', 'relative'),
)
"""Known per-point time fields, in the order they are looked for."""


def guess_time_field(
    names: Iterable[str], name: str = '', unit: str = 'auto', base: str = 'auto'
) -> TimeField | None:
    """The per-point time field of a cloud, from its field names and optional overrides.

    Args:
        names: the cloud's field names.
        name: the field to use; '' looks for one of :data:`TIME_FIELDS`.
        unit: ``'auto'`` (the known field's, else seconds) or one of :data:`TIME_UNITS`.
        base: ``'auto'`` (the known field's, else relative) or one of :data:`TIME_BASES`.

    Returns:
        The field, or None when the cloud has none (or not the one named).

    Raises:
        InputError: an unknown unit or base.
    """
    available = set(names)
    known = {field.name: field for field in TIME_FIELDS}
    if name:
        if name not in available:
            return None
        guess = known.get(name, TimeField(name, 's', 'relative'))
    else:
        guess = next((field for field in TIME_FIELDS if field.name in available), None)
        if guess is None:
            return None
    return TimeField(
        guess.name,
        guess.unit if unit == 'auto' else unit,
        guess.base if base == 'auto' else base,
    )


def point_times_s(values: np.ndarray, field: TimeField, stamp_ns: int) -> np.ndarray:
    """Per-point times relative to the cloud's stamp.

    Args:
        values: (N,) raw values of the time field (any numeric dtype).
        field: its unit and base.
        stamp_ns: the cloud's stamp (ns since the epoch).

    Returns:
        (N,) float64 seconds after the stamp (negative: before it).
    """
    seconds = np.asarray(values, dtype=np.float64).reshape(-1) * TIME_UNITS[field.unit]
    if field.base == 'absolute':
        # Subtract whole seconds first: float64 keeps the sub-microsecond part of the offset.
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        seconds = (seconds - float(sec)) - nanosec * 1e-9
    return seconds


def _skew(vectors: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices of (N, 3) vectors."""
    K = np.zeros((vectors.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -vectors[:, 2], vectors[:, 1]
    K[:, 1, 0], K[:, 1, 2] = vectors[:, 2], -vectors[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -vectors[:, 1], vectors[:, 0]
    return K


def _left_jacobians(rotvecs: np.ndarray) -> np.ndarray:
    """(N, 3, 3) ``V`` of the SE(3) exponential for (N, 3) rotation vectors."""
    theta = np.linalg.norm(rotvecs, axis=1)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    K = _skew(rotvecs)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """(3,) rotation vector of one (3, 3) rotation matrix, through its unit quaternion
    (Shepperd's choice of the largest component, so it is accurate near 0 and near pi).

    The same as ``scipy``'s ``Rotation.from_matrix(R).as_rotvec()`` for a rotation matrix,
    without its per-call overhead (9 against 97 us a call); the tracker takes a few per frame.
    """
    R = np.asarray(R, dtype=np.float64)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    largest = int(np.argmax([trace, R[0, 0], R[1, 1], R[2, 2]]))
    if largest == 0:
        w = 0.5 * np.sqrt(max(1.0 + trace, 0.0))
        f = 0.25 / w
        x, y, z = (R[2, 1] - R[1, 2]) * f, (R[0, 2] - R[2, 0]) * f, (R[1, 0] - R[0, 1]) * f
    else:
        i = largest - 1
        j, k = (i + 1) % 3, (i + 2) % 3
        q = np.empty(3)
        q[i] = 0.5 * np.sqrt(max(1.0 + 2.0 * R[i, i] - trace, 0.0))
        f = 0.25 / q[i]
        w = (R[k, j] - R[j, k]) * f
        q[j], q[k] = (R[j, i] + R[i, j]) * f, (R[k, i] + R[i, k]) * f
        x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = float(np.sqrt(x * x + y * y + z * z))
    scale = 2.0 / w if s < 1e-12 else 2.0 * float(np.arctan2(s, w)) / s
    return scale * np.array([x, y, z])


def se3_log(T: np.ndarray) -> np.ndarray:
    """(6,) twist ``[v, w]`` (m, rad) with ``se3_exp(twist) = T`` (rotation angle below pi)."""
    T = np.asarray(T, dtype=np.float64)
    rotvec = rotation_vector(T[:3, :3])
    return np.concatenate([np.linalg.solve(_left_jacobians(rotvec[None])[0], T[:3, 3]), rotvec])


def se3_exp(twist: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform of a (6,) twist ``[v, w]`` (m, rad)."""
    twist = np.asarray(twist, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(twist[3:]).as_matrix()
    T[:3, 3] = _left_jacobians(twist[None, 3:])[0] @ twist[:3]
    return T


def mean_motion(motions: Sequence[tuple[np.ndarray, float]], dt_s: float) -> np.ndarray:
    """The motion over ``dt_s`` at the mean body velocity of ``motions``.

    Args:
        motions: ``(T_prev_current (4, 4), duration (s) > 0)`` pairs, e.g. the last
            registrations.
        dt_s: duration of the returned motion (s).

    Returns:
        (4, 4) ``exp(dt_s * mean(log(T_i) / dt_i))``.
    """
    if not motions:
        raise InputError('mean_motion needs at least one motion')
    velocities = [se3_log(T) / float(dt) for T, dt in motions]
    return se3_exp(dt_s * np.mean(velocities, axis=0))


def interpolate_motion(T: np.ndarray, fractions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rigid motion ``T`` scaled to each fraction of its duration at constant twist.

    ``exp(f * log(T))``: identity for ``f = 0``, ``T`` for ``f = 1``, extrapolated outside.

    Args:
        T: (4, 4) rigid transform, rotation angle below pi.
        fractions: (N,) scale factors.

    Returns:
        ``R`` (N, 3, 3) and ``t`` (N, 3), float64.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(f'expected a finite (4, 4) transform, got shape {T.shape}')
    fractions = np.asarray(fractions, dtype=np.float64).reshape(-1)
    rotvec = rotation_vector(T[:3, :3])
    twist_t = np.linalg.solve(_left_jacobians(rotvec[None])[0], T[:3, 3])
    rotvecs = fractions[:, None] * rotvec
    R = Rotation.from_rotvec(rotvecs).as_matrix().reshape(-1, 3, 3)
    t = np.einsum('nij,nj->ni', _left_jacobians(rotvecs), fractions[:, None] * twist_t)
    return R, t


def deskew_points(
    points: np.ndarray,
    times_s: np.ndarray,
    T_prev_current: np.ndarray,
    dt_s: float,
    *,
    max_sweep_s: float = MAX_SWEEP_S,
) -> np.ndarray:
    """Move every point to the sensor frame at the stamp, at constant velocity.

    Args:
        points: (N, 3) xyz or (N, 6) xyz + unit normals, each in the sensor frame of its own
            instant (m).
        times_s: (N,) time of each point after the stamp (s).
        T_prev_current: (4, 4) the motion over ``dt_s``: the current frame's pose in the
            previous frame's (e.g. the last registration).
        dt_s: duration of that motion (s), > 0.
        max_sweep_s: largest accepted ``|times_s|`` (s).

    Returns:
        (N, 3) or (N, 6) points (and normals) in the frame of the stamp, the input's dtype.

    Raises:
        InputError: mismatched shapes, non-finite times, ``dt_s <= 0``, or a time farther than
            ``max_sweep_s`` from the stamp (a wrong time unit or base).
    """
    points = np.asarray(points)
    times = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if points.ndim != 2 or points.shape[1] not in (3, 6) or times.shape[0] != points.shape[0]:
        raise InputError(
            f'points (N, 3|6) and times (N,) must match, got {points.shape} and {times.shape}'
        )
    if not dt_s > 0.0:
        raise InputError(f'dt_s must be > 0, got {dt_s}')
    if not np.isfinite(times).all():
        raise InputError('point times must be finite')
    if times.size and float(np.abs(times).max()) > max_sweep_s:
        raise InputError(
            f'point times reach {float(np.abs(times).max()):.3g} s from the stamp (more than '
            f'{max_sweep_s:g} s): wrong time unit or base?'
        )
    # A spinning LiDAR fires its beams together: one motion per distinct time (a sweep of 131k
    # Ouster points has 1,024), the same values as one per point. The times are grouped by
    # their float64 bit patterns: an integer sort, the same groups (about twice as fast).
    bits, inverse = np.unique(np.ascontiguousarray(times).view(np.int64), return_inverse=True)
    R, t = interpolate_motion(T_prev_current, bits.view(np.float64) / dt_s)
    inverse = inverse.reshape(-1)
    out = np.empty_like(points)
    out[:, :3] = _rotate(R, inverse, points[:, :3]) + t[inverse]
    if points.shape[1] == 6:
        out[:, 3:] = _rotate(R, inverse, points[:, 3:])
    return out


def _rotate(R: np.ndarray, inverse: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """(N, 3) float64 ``R[inverse[n]] @ vectors[n]`` for (U, 3, 3) ``R``, entry by entry:
    nine gathers of (N,) columns instead of an (N, 3, 3) stack."""
    v = np.asarray(vectors, dtype=np.float64)
    out = np.empty((v.shape[0], 3))
    for i in range(3):
        row = R[:, i, :]
        out[:, i] = (
            row[:, 0][inverse] * v[:, 0]
            + row[:, 1][inverse] * v[:, 1]
            + row[:, 2][inverse] * v[:, 2]
        )
    return out
