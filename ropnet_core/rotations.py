"""Batched rotations: quaternions (x, y, z, w), Euler angles (degrees, scipy's sequence names:
lower case extrinsic, upper case intrinsic), rotation scaling.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ropnet_core.errors import InputError
from ropnet_core.shape_checks import check_shapes

__all__ = [
    'euler_to_rotmat',
    'quat_to_rotmat',
    'rotmat_to_euler',
    'rotmat_to_quat',
    'scale_rotation',
]

_AXES = 'xyz'


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrices from quaternions.

    Args:
        q: (B, 4) quaternions ``(x, y, z, w)``; normalised here, need not be unit.

    Returns:
        (B, 3, 3) rotation matrices.
    """
    check_shapes(('q', q, 'B 4'))
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z),
        2 * (x * y - z * w),
        2 * (x * z + y * w),
        2 * (x * y + z * w),
        1 - 2 * (x * x + z * z),
        2 * (y * z - x * w),
        2 * (x * z - y * w),
        2 * (y * z + x * w),
        1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Quaternions from rotation matrices (Shepperd's method, stable for every angle).

    Args:
        R: (B, 3, 3) rotation matrices.

    Returns:
        (B, 4) unit quaternions ``(x, y, z, w)`` with ``w >= 0``.
    """
    check_shapes(('R', R, 'B 3 3'))
    m = R.reshape(*R.shape[:-2], 9).unbind(-1)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    # 4 * q_c^2 for each component c in (x, y, z, w); the largest gives the best-conditioned row.
    diag = torch.stack(
        [
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
            1 + m00 + m11 + m22,
        ],
        dim=-1,
    )
    # Row c holds 4 * q_c * (x, y, z, w).
    candidates = torch.stack(
        [
            torch.stack([diag[..., 0], m01 + m10, m02 + m20, m21 - m12], dim=-1),
            torch.stack([m01 + m10, diag[..., 1], m12 + m21, m02 - m20], dim=-1),
            torch.stack([m02 + m20, m12 + m21, diag[..., 2], m10 - m01], dim=-1),
            torch.stack([m21 - m12, m02 - m20, m10 - m01, diag[..., 3]], dim=-1),
        ],
        dim=-2,
    )
    best = diag.argmax(dim=-1)[..., None, None].expand(*diag.shape[:-1], 1, 4)
    q = candidates.gather(-2, best).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(q[..., 3:] < 0, -q, q)


def scale_rotation(R: Tensor, factor: Tensor | float) -> Tensor:
    """The rotations about the same axes by ``factor`` times the angle (geodesic interpolation
    from the identity: ``exp(factor * log(R))``).

    Args:
        R: (B, 3, 3) rotation matrices.
        factor: scalar or (B,) angle scale.

    Returns:
        (B, 3, 3) rotation matrices.
    """
    check_shapes(('R', R, 'B 3 3'))
    q = rotmat_to_quat(R)  # w >= 0: the angle is at most pi
    half = torch.atan2(torch.linalg.vector_norm(q[:, :3], dim=-1), q[:, 3])
    axis = q[:, :3] / torch.sin(half).clamp_min(1e-12)[:, None]
    scaled = torch.as_tensor(factor, dtype=R.dtype, device=R.device) * half
    return quat_to_rotmat(
        torch.cat([axis * torch.sin(scaled)[:, None], torch.cos(scaled)[:, None]], dim=-1)
    )


def _parse_seq(seq: str) -> tuple[tuple[int, int, int], bool]:
    """Axis indices and extrinsic flag of a Tait-Bryan sequence such as ``'xyz'`` or ``'ZYX'``."""
    if (
        not isinstance(seq, str)
        or len(seq) != 3
        or not (seq.islower() or seq.isupper())
        or sorted(seq.lower()) != list(_AXES)
    ):
        raise InputError(
            f'seq must be three distinct axes, all lower case (extrinsic) or all upper case '
            f"(intrinsic), e.g. 'xyz' or 'ZYX'; got {seq!r}"
        )
    i, j, k = (_AXES.index(c) for c in seq.lower())
    return (i, j, k), seq.islower()


def _axis_rotation(axis: int, angle_rad: Tensor) -> Tensor:
    """(B, 3, 3) rotations by ``angle_rad`` (B,) about the coordinate axis ``axis``."""
    c, s = torch.cos(angle_rad), torch.sin(angle_rad)
    one, zero = torch.ones_like(c), torch.zeros_like(c)
    if axis == 0:
        rows = [one, zero, zero, zero, c, -s, zero, s, c]
    elif axis == 1:
        rows = [c, zero, s, zero, one, zero, -s, zero, c]
    else:
        rows = [c, -s, zero, s, c, zero, zero, zero, one]
    return torch.stack(rows, dim=-1).reshape(*c.shape, 3, 3)


def euler_to_rotmat(angles_deg: Tensor, seq: str = 'xyz') -> Tensor:
    """Rotation matrices from Euler angles, matching ``scipy Rotation.from_euler(seq, degrees)``.

    Args:
        angles_deg: (B, 3) angles (degrees), in the order of ``seq``.
        seq: Tait-Bryan sequence; lower case is extrinsic (``'xyz'``: ``R = Rz Ry Rx``), upper
            case intrinsic (``'XYZ'``: ``R = Rx Ry Rz``).

    Returns:
        (B, 3, 3) rotation matrices.
    """
    check_shapes(('angles_deg', angles_deg, 'B 3'))
    axes, extrinsic = _parse_seq(seq)
    angles = torch.deg2rad(angles_deg)
    mats = [_axis_rotation(axis, angles[..., n]) for n, axis in enumerate(axes)]
    if extrinsic:
        mats.reverse()
    return mats[0] @ mats[1] @ mats[2]


def _intrinsic_angles(
    R: Tensor, axes: tuple[int, int, int], zero_first: bool
) -> tuple[Tensor, Tensor, Tensor]:
    """Angles (rad) of ``R = R_i(a) R_j(b) R_k(c)`` for distinct axes ``(i, j, k)``.

    In gimbal lock (``|b|`` = 90 deg) only ``a +- c`` is defined; ``a`` (``zero_first``) or ``c``
    is then set to zero.
    """
    i, j, k = axes
    parity = 1.0 if (j - i) % 3 == 1 else -1.0
    cos_b = torch.sqrt(R[..., i, i] ** 2 + R[..., i, j] ** 2)
    b = torch.atan2(parity * R[..., i, k], cos_b)
    a = torch.atan2(-parity * R[..., j, k], R[..., k, k])
    c = torch.atan2(-parity * R[..., i, j], R[..., i, i])
    # Below sqrt(eps) the two-angle formulas lose more accuracy than zeroing one angle costs.
    locked = cos_b < math.sqrt(torch.finfo(R.dtype).eps)
    zero = torch.zeros_like(a)
    if zero_first:
        a = torch.where(locked, zero, a)
        c = torch.where(locked, torch.atan2(parity * R[..., j, i], R[..., j, j]), c)
    else:
        a = torch.where(locked, torch.atan2(parity * R[..., k, j], R[..., j, j]), a)
        c = torch.where(locked, zero, c)
    return a, b, c


def rotmat_to_euler(R: Tensor, seq: str = 'xyz') -> Tensor:
    """Euler angles of rotation matrices, matching ``scipy Rotation.as_euler(seq, degrees)``.

    The middle angle lies in [-90, 90], the others in [-180, 180]. In gimbal lock the third angle
    is set to zero, as scipy does.

    Args:
        R: (B, 3, 3) rotation matrices (float32 or float64).
        seq: Tait-Bryan sequence, see :func:`euler_to_rotmat`.

    Returns:
        (B, 3) angles (degrees), in the order of ``seq``.
    """
    check_shapes(('R', R, 'B 3 3'))
    axes, extrinsic = _parse_seq(seq)
    if extrinsic:
        # Extrinsic (i, j, k) with angles (a, b, c) is intrinsic (k, j, i) with (c, b, a).
        c, b, a = _intrinsic_angles(R, axes[::-1], zero_first=True)
    else:
        a, b, c = _intrinsic_angles(R, axes, zero_first=False)
    return torch.rad2deg(torch.stack([a, b, c], dim=-1))
