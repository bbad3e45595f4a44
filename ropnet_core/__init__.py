"""ROPNet: partial-to-partial point cloud registration with representative overlapping points.

The ROS-free core: network, geometry, data, training, evaluation and the scan ``Registrar``.
The names a user needs are importable from here::

    >>> import numpy as np
    >>> from ropnet_core import Registrar, RegistrarConfig
    >>> registrar = Registrar(RegistrarConfig())          # the packaged checkpoint
    >>> cloud = np.random.default_rng(0).normal(size=(2000, 3)) * (1.0, 0.6, 0.3)
    >>> result = registrar.register(cloud, cloud)         # (N, 3) or (N, 6) arrays, metres
    >>> result.T_target_source.shape, bool(result.valid)
    ((4, 4), True)

They are loaded on first use, so ``import ropnet_core.errors`` (or any light submodule) does not
import torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = '0.1.0'

_EXPORTS = {
    'CheckpointError': 'ropnet_core.errors',
    'DatasetError': 'ropnet_core.errors',
    'InputError': 'ropnet_core.errors',
    'ModelConfig': 'ropnet_core.config',
    'PairConfig': 'ropnet_core.config',
    'PreparedCloud': 'ropnet_core.preprocess',
    'ROPNet': 'ropnet_core.model',
    'ROPNetOutput': 'ropnet_core.model',
    'RegistrationError': 'ropnet_core.errors',
    'Registrar': 'ropnet_core.registration',
    'RegistrarConfig': 'ropnet_core.registration',
    'Registration': 'ropnet_core.registration',
    'RopnetError': 'ropnet_core.errors',
    'canonical_frame': 'ropnet_core.frames',
    'format_trace': 'ropnet_core.registration',
    'load_model': 'ropnet_core.checkpoint',
    'pair_in_frame': 'ropnet_core.frames',
    'random_frame': 'ropnet_core.frames',
    'registration_errors': 'ropnet_core.metrics',
}

__all__ = [
    'CheckpointError',
    'DatasetError',
    'InputError',
    'ModelConfig',
    'PairConfig',
    'PreparedCloud',
    'ROPNet',
    'ROPNetOutput',
    'Registrar',
    'RegistrarConfig',
    'Registration',
    'RegistrationError',
    'RopnetError',
    'canonical_frame',
    'format_trace',
    'load_model',
    'pair_in_frame',
    'random_frame',
    'registration_errors',
]

if TYPE_CHECKING:
    from ropnet_core.checkpoint import load_model
    from ropnet_core.config import ModelConfig, PairConfig
    from ropnet_core.errors import (
        CheckpointError,
        DatasetError,
        InputError,
        RegistrationError,
        RopnetError,
    )
    from ropnet_core.frames import canonical_frame, pair_in_frame, random_frame
    from ropnet_core.metrics import registration_errors
    from ropnet_core.model import ROPNet, ROPNetOutput
    from ropnet_core.preprocess import PreparedCloud
    from ropnet_core.registration import Registrar, RegistrarConfig, Registration, format_trace


def __getattr__(name: str) -> Any:
    """Import an exported name from its module on first use (PEP 562)."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
