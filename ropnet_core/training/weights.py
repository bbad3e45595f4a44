"""Weights-only checkpoints of ROPNet: exported from a training state, averaged over runs, and
the weights a new run starts from (``--init-from``, ``--init-partial``)."""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Sequence
from pathlib import Path

import torch

from ropnet_core.checkpoint import load_checkpoint, load_model, save_checkpoint
from ropnet_core.errors import CheckpointError, InputError
from ropnet_core.model import ROPNet

__all__ = [
    'WEIGHTS_KIND',
    'average_weights',
    'copy_matching_weights',
    'export_weights',
    'weights_digest',
]

WEIGHTS_KIND = 'ropnet-weights'
"""``extra['kind']`` of a weights-only checkpoint (:func:`export_weights`, ``last_ema.pt``)."""
PPF_CHANNELS = 4
"""Channels of a point pair feature (distance and three angles)."""
_PPF_FIRST = 'embedding.first.weight'


def weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 over the names and exact bytes of a module's state dict."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


def copy_matching_weights(
    model: torch.nn.Module, source: torch.nn.Module
) -> tuple[list[str], list[str]]:
    """Copy into ``model`` every tensor of ``source`` with the same name and shape.

    One tensor is adapted rather than matched: a rotation-invariant PPF embedding's first layer
    (4 input channels, the PPFs alone) takes the PPF columns, the last 4, of a first layer that
    also reads coordinates (10 channels: ``[m_i, m_i - x, PPF_i]``).

    Returns:
        ``(copied, kept)``: the names copied and the names of ``model`` left as they were.

    Raises:
        InputError: no tensor matches (the checkpoint is of another network altogether).
    """
    target = model.state_dict()
    offered = source.state_dict()
    copied = [k for k, v in target.items() if k in offered and offered[k].shape == v.shape]
    adapted = {
        name: offered[name][:, -PPF_CHANNELS:]
        for name, value in target.items()
        if name.endswith(_PPF_FIRST)
        and name in offered
        and value.shape[1] == PPF_CHANNELS
        and offered[name].shape == (value.shape[0], PPF_CHANNELS + 6)
    }
    if not copied:
        raise InputError(
            '--init-partial: no tensor of the checkpoint matches this model in name and shape'
        )
    with torch.no_grad():
        for name in copied:
            target[name].copy_(offered[name])
        for name, value in adapted.items():
            target[name].copy_(value)
    copied += list(adapted)
    done = set(copied)
    return copied, [k for k in target if k not in done]


def export_weights(
    checkpoint: str | os.PathLike[str],
    destination: str | os.PathLike[str],
    half: bool = True,
    *,
    test_iterations: int | None = None,
) -> Path:
    """Weights-only copy of a training checkpoint (no optimiser or RNG state), e.g. to package.

    The config, epoch, global step and validation metrics are kept in ``extra``.

    Args:
        checkpoint: a ``last.pt`` or ``best.pt``.
        destination: the file to write (atomically).
        half: store the weights as fp16 (half the size; loaded back as fp32).
        test_iterations: TFMR iterations the exported network runs at test time
            (``tfmr.iters_test``, chosen on tuning pairs); None keeps the checkpoint's.

    Raises:
        CheckpointError: ``checkpoint`` is missing or unreadable.
        InputError: ``test_iterations`` is below 1.
    """
    state, model_config, extra = load_checkpoint(checkpoint)
    if test_iterations is not None:
        if int(test_iterations) < 1:
            raise InputError(f'test_iterations must be >= 1, got {test_iterations}')
        tfmr = dataclasses.replace(model_config.tfmr, iters_test=int(test_iterations))
        model_config = dataclasses.replace(model_config, tfmr=tfmr)
    model = ROPNet(model_config)
    model.load_state_dict(state)
    kept = {
        key: extra[key]
        for key in ('config', 'epoch', 'global_step', 'best_error_r', 'val')
        if key in extra
    }
    config = kept.get('config')
    if test_iterations is not None and isinstance(config, dict) and 'model' in config:
        model_section = dict(config['model'])
        model_section['tfmr'] = {
            **model_section.get('tfmr', {}),
            'iters_test': int(test_iterations),
        }
        kept['config'] = {**config, 'model': model_section}
    kept.update(kind=WEIGHTS_KIND, source=str(checkpoint))
    return save_checkpoint(destination, model, kept, half=half)


def average_weights(
    checkpoints: Sequence[str | os.PathLike[str]],
    destination: str | os.PathLike[str],
    half: bool = True,
) -> Path:
    """Weights-only checkpoint whose weights are the uniform mean of ``checkpoints``' (a soup).

    Meant for runs that share one ancestor (fine-tuning cycles ``--init-from`` the same weights),
    whose averages stay in one basin. Floating-point tensors are averaged in fp32; integer ones,
    if a config has any, are taken from the first checkpoint.

    Args:
        checkpoints: two or more checkpoints of one model config (training or weights-only).
        destination: the file to write (atomically).
        half: store the weights as fp16.

    Raises:
        InputError: fewer than two checkpoints.
        CheckpointError: one is missing, unreadable or not a valid network (see
            :func:`~ropnet_core.checkpoint.load_model`), or their model configs differ.
    """
    if len(checkpoints) < 2:
        raise InputError(f'averaging needs two or more checkpoints, got {len(checkpoints)}')
    models = [load_model(path) for path in checkpoints]
    for path, other in zip(checkpoints[1:], models[1:]):
        if other.config != models[0].config:
            raise CheckpointError(
                f'{path} has another model config than {checkpoints[0]}; '
                'only checkpoints of one architecture can be averaged'
            )
    states = [m.state_dict() for m in models]
    model = models[0]
    model.load_state_dict(
        {
            k: sum(s[k] for s in states) / len(states) if v.is_floating_point() else v
            for k, v in states[0].items()
        }
    )
    extra = {
        'kind': WEIGHTS_KIND,
        'source': ', '.join(str(p) for p in checkpoints),
        'averaged': len(checkpoints),
    }
    return save_checkpoint(destination, model, extra, half=half)
