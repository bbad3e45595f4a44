"""Field checks shared by the configuration sections: each raises :class:`InputError` naming
``Section.field``."""

from __future__ import annotations

from typing import Any

import numpy as np

from ropnet_core.errors import InputError

__all__ = ['boolean', 'choice', 'integer', 'number', 'numbers']


def where(section: Any, name: str) -> str:
    return f'{type(section).__name__}.{name}'


def number(section: Any, name: str, low: float, high: float | None = None) -> None:
    """A finite real >= ``low`` (and <= ``high``); None passes where the default is None."""
    value = getattr(section, name)
    if value is None and getattr(type(section), name, 0) is None:
        return
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not np.isfinite(value)
        or value < low
    ):
        raise InputError(f'{where(section, name)} must be a number >= {low}, got {value!r}')
    if high is not None and value > high:
        raise InputError(f'{where(section, name)} must be in [{low}, {high}], got {value}')


def integer(section: Any, name: str, low: int) -> None:
    """An integer >= ``low``; None passes where the default is None."""
    value = getattr(section, name)
    if value is None and getattr(type(section), name, 0) is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise InputError(f'{where(section, name)} must be an integer >= {low}, got {value!r}')


def numbers(section: Any, name: str, positive: bool) -> None:
    """A tuple of finite (or positive) reals."""
    value = getattr(section, name)
    if not isinstance(value, tuple) or not all(
        isinstance(v, (int, float))
        and not isinstance(v, bool)
        and np.isfinite(v)
        and (v > 0 or not positive)
        for v in value
    ):
        kind = 'positive' if positive else 'finite'
        raise InputError(
            f'{where(section, name)} must be a tuple of {kind} numbers, got {value!r}'
        )


def boolean(section: Any, name: str) -> None:
    if not isinstance(getattr(section, name), bool):
        raise InputError(f'{where(section, name)} must be a bool')


def choice(section: Any, name: str, choices: tuple[str, ...]) -> None:
    value = getattr(section, name)
    if value not in choices:
        raise InputError(f'{where(section, name)} must be one of {choices}, got {value!r}')
