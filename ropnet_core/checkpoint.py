"""Checkpoints: a safe format (plain tensors and primitives, loaded with ``weights_only=True``).

A checkpoint is a dict::

    {'format': 'ropnet-checkpoint', 'version': 1,
     'model_config': {...nested ModelConfig...},
     'state_dict': {name: tensor},          # fp16 or fp32 storage
     'extra': {...}}                        # training state, metrics, provenance

Training-state checkpoints (optimiser, scheduler, RNG) are written by ``ropnet_core.train``
through :func:`save_checkpoint` ``extra``. Nothing here ever unpickles arbitrary objects.
"""

from __future__ import annotations

import os
import tempfile
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from ropnet_core.config import ModelConfig, config_from_dict, config_to_dict
from ropnet_core.errors import CheckpointError, InputError
from ropnet_core.model import ROPNet

__all__ = [
    'DEFAULT_CHECKPOINT_NAME',
    'default_checkpoint_path',
    'load_checkpoint',
    'load_model',
    'save_checkpoint',
]

FORMAT = 'ropnet-checkpoint'
VERSION = 1
DEFAULT_CHECKPOINT_NAME = 'ropnet_default.pt'


def default_checkpoint_path() -> Path:
    """Path of the checkpoint shipped inside the package (it may not exist in a bare tree)."""
    return Path(str(resources.files('ropnet_core') / 'weights' / DEFAULT_CHECKPOINT_NAME))


def save_checkpoint(path: str | os.PathLike[str], model: ROPNet,
                    extra: dict[str, Any] | None = None, half: bool = False) -> Path:
    """Write ``model`` (and ``extra``) atomically: a crash never leaves a half-written file.

    Args:
        path: destination file.
        model: the network; its config is stored beside the weights.
        extra: plain data (tensors, numbers, strings, lists, dicts) kept with the weights.
        half: store floating-point weights as fp16 (halves the file; loaded back as fp32).

    Returns:
        The path written.
    """
    path = Path(path)
    state = {name: (t.detach().cpu().half() if half and t.is_floating_point()
                    else t.detach().cpu().clone())
             for name, t in model.state_dict().items()}
    payload = {'format': FORMAT, 'version': VERSION,
               'model_config': config_to_dict(model.config), 'state_dict': state,
               'extra': extra or {}}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + '.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as handle:
            torch.save(payload, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | os.PathLike[str]
                    ) -> tuple[dict[str, torch.Tensor], ModelConfig, dict[str, Any]]:
    """Read a checkpoint without executing pickled code.

    Returns:
        ``(state_dict, model_config, extra)``; floating-point weights as fp32.

    Raises:
        CheckpointError: missing, unreadable, truncated, or not a ROPNet checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f'checkpoint {path} does not exist')
    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f'checkpoint {path} cannot be read ({type(err).__name__}: '
                              f'{str(err).splitlines()[0] if str(err) else "no detail"})') from err
    if not isinstance(payload, dict) or payload.get('format') != FORMAT:
        raise CheckpointError(f'{path} is not a ROPNet checkpoint (no "format": "{FORMAT}")')
    if payload.get('version') != VERSION:
        raise CheckpointError(f'{path} has checkpoint version {payload.get("version")}, '
                              f'this package reads version {VERSION}')
    try:
        config = config_from_dict(ModelConfig, payload.get('model_config'))
    except InputError as err:
        raise CheckpointError(f'{path}: its model config does not match this package: {err}'
                              ) from err
    state = payload.get('state_dict')
    if not isinstance(state, dict):
        raise CheckpointError(f'{path} holds no state_dict')
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}
    return state, config, dict(payload.get('extra') or {})


def load_model(path: str | os.PathLike[str] | None = None, device: str | torch.device = 'cpu',
               config: ModelConfig | None = None) -> ROPNet:
    """Build the network from a checkpoint, in eval mode.

    Args:
        path: checkpoint file; ``None`` selects the packaged default.
        device: where the weights go.
        config: if given, the checkpoint's config must equal it.

    Raises:
        CheckpointError: the file is missing or does not match the architecture, naming the
            file and the mismatching keys or shapes.
    """
    path = default_checkpoint_path() if path is None else Path(path)
    if not path.is_file():
        raise CheckpointError(f'checkpoint {path} does not exist'
                              + (' (no default checkpoint is packaged)'
                                 if path == default_checkpoint_path() else ''))
    state, stored_config, _ = load_checkpoint(path)
    if config is not None and config != stored_config:
        raise CheckpointError(f'{path} was trained with a different model config: '
                              f'{config_to_dict(stored_config)} != {config_to_dict(config)}')
    model = ROPNet(stored_config)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(f'{k}: {tuple(state[k].shape)} vs {tuple(v.shape)}'
                   for k, v in expected.items() if k in state and state[k].shape != v.shape)
    if missing or unexpected or wrong:
        raise CheckpointError(
            f'{path} does not match the ROPNet architecture: missing {missing[:5]}, '
            f'unexpected {unexpected[:5]}, shape mismatches {wrong[:5]}')
    model.load_state_dict(state)
    return model.to(device).eval()
