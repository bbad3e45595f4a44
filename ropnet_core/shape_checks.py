"""Shape checks of batched tensors, and the working dtype of the geometry."""

from __future__ import annotations

import torch
from torch import Tensor

from ropnet_core.errors import InputError

__all__ = ['check_shapes', 'work_dtype']


def check_shapes(*specs: tuple[str, object, str]) -> dict[str, int]:
    """Check that tensors have the expected rank and sizes, consistently across arguments.

    Args:
        *specs: ``(name, value, spec)`` triples; ``spec`` names each dimension, space separated:
            digits are fixed sizes, other names must agree wherever they recur
            (e.g. ``('src', src, 'B N 3'), ('tgt', tgt, 'B N 3')``).

    Returns:
        The size bound to each symbolic dimension name.

    Raises:
        InputError: A value is not a tensor or does not match its spec.
    """
    sizes: dict[str, int] = {}
    for name, value, spec in specs:
        dims = spec.split()
        if not isinstance(value, Tensor):
            raise InputError(f'{name} must be a torch.Tensor, got {type(value).__name__}')
        if value.ndim != len(dims):
            raise InputError(
                f'{name} must have shape ({", ".join(dims)}), got {tuple(value.shape)}'
            )
        for dim, size in zip(dims, value.shape, strict=True):
            expected = int(dim) if dim.isdigit() else sizes.setdefault(dim, size)
            if size != expected:
                raise InputError(
                    f'{name} must have shape ({", ".join(dims)}) with {dim}={expected}, '
                    f'got {tuple(value.shape)}'
                )
    return sizes


def work_dtype(dtype: torch.dtype) -> torch.dtype:
    """Dtype for numerically sensitive steps: at least float32 (bf16/f16/int are promoted)."""
    return torch.promote_types(dtype, torch.float32)
