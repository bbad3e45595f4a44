"""Rigid-motion helpers shared by the registration stages (numpy, (4, 4) float64)."""

from __future__ import annotations

import numpy as np

__all__ = [
    'RIGID_TOL',
    'fixed_subset',
    'project_to_rotation',
    'rigidity_error',
    'rotation_angle_deg',
]

RIGID_TOL = 1e-3
"""Largest ``|R^T R - I|`` entry (and ``|det R - 1|``) accepted as a rotation."""


def rigidity_error(T: np.ndarray) -> float:
    """Largest deviation of ``T`` from a rigid motion (orthonormality, det, last row); inf if
    any entry is not finite or the shape is not (4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return float('inf')
    R = T[:3, :3]
    return float(
        max(
            np.abs(R.T @ R - np.eye(3)).max(),
            abs(np.linalg.det(R) - 1.0),
            np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max(),
        )
    )


def project_to_rotation(T: np.ndarray) -> np.ndarray:
    """``T`` (4, 4) with its rotation block replaced by the nearest rotation (SVD, det +1)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = U @ D @ Vt
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


def rotation_angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Angle (deg) of the rotation between the rotation blocks of two (4, 4) transforms."""
    cosine = (np.trace(T_a[:3, :3] @ T_b[:3, :3].T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def fixed_subset(count: int, size: int, seed: int) -> np.ndarray | slice:
    """(size,) indices of a repeatable random subset of ``count`` points; all of them (a slice,
    so nothing is copied) when there are no more than ``size``."""
    if count <= size:
        return slice(None)
    return np.random.default_rng(seed).choice(count, size, replace=False)
