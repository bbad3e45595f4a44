"""Starting transforms for ICP: rotation vectors to matrices, starts perturbed about a pivot
and starts turned about the principal axes of a cloud (numpy).
"""

from __future__ import annotations

import numpy as np

__all__ = ['perturbed_starts', 'principal_axes', 'rotations_from_vectors', 'turned_starts']


def rotations_from_vectors(omega: np.ndarray) -> np.ndarray:
    """(H, 3, 3) rotations of the (H, 3) rotation vectors ``omega`` (rad), by Rodrigues."""
    angle = np.linalg.norm(omega, axis=1)
    # Below 1e-12 rad the rotation is the identity (the axis is left at zero).
    k = np.where((angle >= 1e-12)[:, None], omega / np.maximum(angle, 1e-12)[:, None], 0.0)
    K = np.zeros((omega.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(0, 2, 1)
    s, c = np.sin(angle)[:, None, None], (1.0 - np.cos(angle))[:, None, None]
    return np.eye(3) + s * K + c * (K @ K)


def perturbed_starts(T: np.ndarray, pivot: np.ndarray, count: int, angle_rad: float) -> np.ndarray:
    """``T`` and ``count`` copies of it turned by ``angle_rad`` about ``pivot``.

    The axes are fixed and spread over the sphere (the first ``count`` of the 8 cube diagonals,
    then the 6 face normals, then a golden-angle spiral), so a registration is repeatable.

    Args:
        T: (4, 4) estimate of ``T_target_source``.
        pivot: (3,) point of the target frame the rotations keep fixed (e.g. the moved source
            centroid, so the starts turn the cloud in place).
        count: extra starts.
        angle_rad: how far each extra start is turned.

    Returns:
        (1 + count, 4, 4) float64; row 0 is ``T``.
    """
    axes = [
        np.array(v, dtype=np.float64)
        for v in np.array(np.meshgrid([1, -1], [1, -1], [1, -1], indexing='ij')).reshape(3, -1).T
    ]
    axes += [np.eye(3)[i] * s for i in range(3) for s in (1, -1)]
    golden = np.pi * (3.0 - np.sqrt(5.0))
    for i in range(max(0, count - len(axes))):
        z = 1.0 - 2.0 * (i + 0.5) / max(1, count - 14)
        r = np.sqrt(max(0.0, 1.0 - z * z))
        axes.append(np.array([r * np.cos(golden * i), r * np.sin(golden * i), z]))
    axes_arr = np.stack(axes[:count]) if count else np.zeros((0, 3))
    axes_arr /= np.linalg.norm(axes_arr, axis=1, keepdims=True).clip(1e-12)
    return np.concatenate(
        [
            np.asarray(T, dtype=np.float64)[None],
            _turned(T, pivot, rotations_from_vectors(axes_arr * angle_rad)),
        ]
    )


def _turned(T: np.ndarray, pivot: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(H, 4, 4) copies of ``T`` (4, 4) followed by each rotation of ``R`` (H, 3, 3) about
    ``pivot`` (3,)."""
    starts = np.repeat(np.asarray(T, dtype=np.float64)[None], R.shape[0], axis=0)
    starts[:, :3, :3] = R @ T[:3, :3]
    starts[:, :3, 3] = np.einsum('hij,j->hi', R, T[:3, 3] - pivot) + pivot
    return starts


def principal_axes(points: np.ndarray, max_points: int = 4096) -> np.ndarray:
    """The principal axes of a cloud, largest spread first.

    Args:
        points: (N, 3), N >= 1.
        max_points: an evenly strided subset of at most this many points is used.

    Returns:
        (3, 3) float64, one unit axis per row.
    """
    subset = points[:: max(1, points.shape[0] // max_points)].astype(np.float64)
    centred = subset - subset.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)  # ascending eigenvalues
    return vectors[:, ::-1].T.copy()


def turned_starts(
    T: np.ndarray, pivot: np.ndarray, axes: np.ndarray, angles_rad: np.ndarray
) -> np.ndarray:
    """``T`` turned about ``pivot`` by each angle about each axis (axis-major order).

    Far from ``T`` where :func:`perturbed_starts` stays near it: a turn about a principal axis
    of the target (e.g. a gear's by one tooth, a bent pipe's along its bend) reaches the other
    poses a nearly symmetric shape fits almost as well.

    Args:
        T: (4, 4) estimate of ``T_target_source``.
        pivot: (3,) point of the target frame the rotations keep fixed.
        axes: (A, 3) unit rotation axes, e.g. :func:`principal_axes` of the target.
        angles_rad: (K,) turn angles.

    Returns:
        (A * K, 4, 4) float64.
    """
    angles = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    vectors = np.asarray(axes, dtype=np.float64)[:, None, :] * angles[None, :, None]
    return _turned(T, pivot, rotations_from_vectors(vectors.reshape(-1, 3)))
