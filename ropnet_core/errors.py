"""Error classes of ``ropnet_core``; entry points turn them into exit codes."""

from __future__ import annotations

__all__ = [
    'CheckpointError',
    'DatasetError',
    'InputError',
    'RegistrationError',
    'RopnetError',
]


class RopnetError(Exception):
    """Base class of every error raised on purpose by ``ropnet_core``."""


class InputError(RopnetError, ValueError):
    """An array, cloud or argument has the wrong shape, type or values."""


class CheckpointError(RopnetError):
    """A checkpoint is missing, unreadable, or does not match the model."""


class DatasetError(RopnetError):
    """A dataset or pairs file is missing or does not follow its layout."""


class RegistrationError(RopnetError):
    """Registration could not be carried out."""
