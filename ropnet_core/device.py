"""Devices shared by training and inference: names to devices, bf16 autocast, synchronisation,
and moving a batch of pairs onto a device."""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from ropnet_core.errors import InputError

__all__ = ['autocast', 'batch_to_device', 'resolve_device', 'synchronize']


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """Turn ``auto``/``cpu``/``cuda``/``cuda:N`` into a device; under torchrun ``cuda`` means
    ``cuda:LOCAL_RANK``.

    Raises:
        InputError: unknown name, or CUDA asked for but not available.
    """
    if name == 'auto':
        name = 'cuda' if torch.cuda.is_available() else 'cpu'
    if name == 'cpu':
        return torch.device('cpu')
    if name == 'cuda' or name.startswith('cuda:'):
        if not torch.cuda.is_available():
            raise InputError(
                f'device {name!r} asked for, but this torch build or machine has no CUDA device'
            )
        if name == 'cuda':
            return torch.device('cuda', local_rank)
        try:
            return torch.device(name)
        except RuntimeError as err:
            raise InputError(f'unknown device {name!r}: {err}') from err
    raise InputError(f'unknown device {name!r}; use auto, cpu, cuda or cuda:N')


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager[Any]:
    """bf16 autocast on ``device`` (CPU or CUDA) when ``enabled``, else a no-op context."""
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=enabled)


def synchronize(device: torch.device) -> None:
    """Wait for queued kernels, so that wall-clock timings cover the work (CUDA only)."""
    if device.type == 'cuda':
        torch.cuda.synchronize(device)


def batch_to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, torch.Tensor]:
    """Move the tensors of a batch to ``device`` (floats as float32); other values are dropped.

    Args:
        batch: collated batch; numpy arrays are converted.
        device: target device.
    """
    moved: dict[str, torch.Tensor] = {}
    for name, value in batch.items():
        if isinstance(value, np.ndarray):
            value = torch.from_numpy(value)
        if not isinstance(value, torch.Tensor):
            continue
        if value.is_floating_point():
            value = value.float()
        moved[name] = value.to(device, non_blocking=True)
    return moved
