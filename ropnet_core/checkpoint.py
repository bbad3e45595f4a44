"""Checkpoints: a safe format (plain tensors and primitives, loaded with ``weights_only=True``).

A checkpoint is a dict::

    {'format': 'ropnet-checkpoint', 'version': 1,
     'model_config': {...nested ModelConfig...},
     'state_dict': {name: tensor},          # fp16 or fp32 storage
     'extra': {...}}                        # training state, metrics, provenance

Training-state checkpoints (optimiser, scheduler, RNG) are written by ``ropnet_core.training``
through :func:`save_checkpoint` ``extra``. Nothing here ever unpickles arbitrary objects.
"""

from __future__ import annotations

import os
import pickle  # only for its UnpicklingError: nothing is ever unpickled with it
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from ropnet_core.atomic import atomic_open
from ropnet_core.config import ModelConfig, config_from_dict, config_to_dict
from ropnet_core.errors import CheckpointError, InputError
from ropnet_core.model import ROPNet

__all__ = [
    'CHECKPOINT_SUFFIXES',
    'DEFAULT_CHECKPOINT_NAME',
    'default_checkpoint_path',
    'load_checkpoint',
    'load_model',
    'save_checkpoint',
    'validate_checkpoint_path',
]

FORMAT = 'ropnet-checkpoint'
VERSION = 1
DEFAULT_CHECKPOINT_NAME = 'ropnet_default.pt'
CHECKPOINT_SUFFIXES = ('.pt', '.pth')
"""What a checkpoint file name ends in (torch's conventions)."""


def default_checkpoint_path() -> Path:
    """Path of the checkpoint shipped inside the package (it may not exist in a bare tree)."""
    return Path(str(resources.files('ropnet_core') / 'weights' / DEFAULT_CHECKPOINT_NAME))


def save_checkpoint(
    path: str | os.PathLike[str],
    model: ROPNet,
    extra: dict[str, Any] | None = None,
    half: bool = False,
) -> Path:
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
    state = {
        name: (
            t.detach().cpu().half() if half and t.is_floating_point() else t.detach().cpu().clone()
        )
        for name, t in model.state_dict().items()
    }
    payload = {
        'format': FORMAT,
        'version': VERSION,
        'model_config': config_to_dict(model.config),
        'state_dict': state,
        'extra': extra or {},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path) as handle:
        torch.save(payload, handle)
    return path


def validate_checkpoint_path(path: str | os.PathLike[str]) -> Path:
    """``path`` as a :class:`Path` once it is known to name a readable checkpoint file.

    Used for every checkpoint path that comes from a parameter or an argument.

    Raises:
        CheckpointError: the path does not exist, is a directory or another non-regular file,
            or its suffix is not one of :data:`CHECKPOINT_SUFFIXES`; the message names it.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f'checkpoint {path} does not exist')
    if path.is_dir():
        raise CheckpointError(f'checkpoint {path} is a directory, not a checkpoint file')
    if not path.is_file():
        raise CheckpointError(f'checkpoint {path} is not a regular file')
    if path.suffix.lower() not in CHECKPOINT_SUFFIXES:
        raise CheckpointError(
            f'checkpoint {path} has the suffix {path.suffix!r}; a checkpoint '
            f'file ends in {" or ".join(CHECKPOINT_SUFFIXES)}'
        )
    return path


def _read_error(path: Path, err: Exception) -> CheckpointError:
    """A CheckpointError naming ``path`` and the gist of torch's (often long) message."""
    text = str(err)
    if 'WeightsUnpickler error:' in text:
        # torch's weights-only unpickler: the detail follows its marker.
        text = text.split('WeightsUnpickler error:', 1)[1]
    detail = next((line.strip() for line in text.splitlines() if line.strip()), 'no detail')
    if isinstance(err, pickle.UnpicklingError) and 'Unsupported global' in detail:
        return CheckpointError(
            f'checkpoint {path} cannot be read: it holds pickled objects other than tensors '
            f'and plain data, which are never loaded (weights_only=True): {detail}'
        )
    return CheckpointError(
        f'checkpoint {path} cannot be read ({type(err).__name__}: {detail}); '
        'it is truncated, damaged or not a torch file'
    )


def load_checkpoint(
    path: str | os.PathLike[str],
) -> tuple[dict[str, torch.Tensor], ModelConfig, dict[str, Any]]:
    """Read a checkpoint without executing pickled code.

    Returns:
        ``(state_dict, model_config, extra)``; floating-point weights as fp32.

    Raises:
        CheckpointError: missing, not a file, wrong suffix, empty, unreadable, truncated,
            holding pickled code, or not a ROPNet checkpoint; the message names the file and
            what is wrong.
    """
    path = validate_checkpoint_path(path)
    if path.stat().st_size == 0:
        raise CheckpointError(f'checkpoint {path} is empty (0 bytes)')
    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:  # torch raises many types for truncated or foreign files
        raise _read_error(path, err) from err
    if not isinstance(payload, dict) or payload.get('format') != FORMAT:
        raise CheckpointError(f'{path} is not a ROPNet checkpoint (no "format": "{FORMAT}")')
    if payload.get('version') != VERSION:
        raise CheckpointError(
            f'{path} has checkpoint version {payload.get("version")}, '
            f'this package reads version {VERSION}'
        )
    stored_config = payload.get('model_config')
    if not isinstance(stored_config, dict):
        raise CheckpointError(
            f'{path}: model_config must be a mapping, got {type(stored_config).__name__}'
        )
    try:
        config = config_from_dict(ModelConfig, stored_config)
    except (InputError, TypeError, ValueError) as err:
        raise CheckpointError(
            f'{path}: its model config does not match this package: {err}'
        ) from err
    state = payload.get('state_dict')
    if not isinstance(state, dict):
        raise CheckpointError(f'{path} holds no state_dict')
    not_tensors = sorted(
        str(k)
        for k, v in state.items()
        if not isinstance(k, str) or not isinstance(v, torch.Tensor)
    )
    if not_tensors:
        raise CheckpointError(
            f'{path}: state_dict entries that are not named tensors: {not_tensors[:5]}'
        )
    extra = payload.get('extra')
    if extra is not None and not isinstance(extra, dict):
        raise CheckpointError(f'{path}: extra must be a mapping, got {type(extra).__name__}')
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}
    return state, config, dict(extra or {})


def _config_differences(stored: Any, expected: Any, prefix: str = '') -> list[str]:
    """``'key: stored vs expected'`` for every leaf where two config dicts differ."""
    if isinstance(stored, dict) and isinstance(expected, dict):
        out: list[str] = []
        for key in sorted(set(stored) | set(expected)):
            out += _config_differences(
                stored.get(key, '<missing>'), expected.get(key, '<missing>'), f'{prefix}{key}.'
            )
        return out
    if stored == expected:
        return []
    return [f'{prefix.rstrip(".")}: {stored!r} in the file, {expected!r} expected']


def load_model(
    path: str | os.PathLike[str] | None = None,
    device: str | torch.device = 'cpu',
    config: ModelConfig | None = None,
) -> ROPNet:
    """Build the network from a checkpoint, in eval mode.

    Args:
        path: checkpoint file; ``None`` selects the packaged default.
        device: where the weights go.
        config: if given, the checkpoint's config must equal it.

    Raises:
        CheckpointError: the file is missing or unreadable (see :func:`load_checkpoint`), its
            config differs from ``config`` or cannot build a ROPNet, its weights do not match
            the architecture or are not finite; the message names the file and the mismatching
            config fields, keys or shapes.
    """
    if path is None:
        path = default_checkpoint_path()
        if not path.is_file():
            raise CheckpointError(
                f'checkpoint {path} does not exist (no default checkpoint is packaged)'
            )
    path = Path(path)
    state, stored_config, _ = load_checkpoint(path)
    if config is not None and config != stored_config:
        differences = _config_differences(config_to_dict(stored_config), config_to_dict(config))
        raise CheckpointError(
            f'{path} was trained with a different model config: ' + '; '.join(differences[:8])
        )
    try:
        model = ROPNet(stored_config)
    except Exception as err:  # a config of the right types can still describe no network
        raise CheckpointError(
            f'{path}: its model config cannot build a ROPNet ({type(err).__name__}: {err})'
        ) from err
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(
        f'{k}: {tuple(state[k].shape)} vs {tuple(v.shape)}'
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    )
    if missing or unexpected or wrong:
        raise CheckpointError(
            f'{path} does not match the ROPNet architecture: missing {missing[:5]}, '
            f'unexpected {unexpected[:5]}, shape mismatches {wrong[:5]}'
        )
    non_finite = sorted(
        k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())
    )
    if non_finite:
        raise CheckpointError(f'{path} holds non-finite (NaN/Inf) weights in {non_finite[:5]}')
    model.load_state_dict(state)
    return model.to(device).eval()
