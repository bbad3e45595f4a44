"""Shared pytest fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope='session')
def repo_root() -> Path:
    """The repository root (the folder holding ``setup.py`` and ``package.xml``)."""
    return Path(__file__).resolve().parents[1]
