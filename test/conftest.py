"""Shared pytest fixtures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from icp_double import make_transform
from synthetic_scenes import SMALL_MODEL, room

from ropnet_core.model import ROPNet


@pytest.fixture(scope='session')
def repo_root() -> Path:
    """The repository root (the folder holding ``setup.py`` and ``package.xml``)."""
    return Path(__file__).resolve().parents[1]


# Registration -------------------------------------------------------------------------------


@pytest.fixture(scope='module')
def small_ropnet() -> ROPNet:
    """A small ROPNet with fixed random weights, in eval mode."""
    torch.manual_seed(0)
    return ROPNet(SMALL_MODEL).eval()


@pytest.fixture(scope='module')
def scan_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two independent scans of one room, the source from a moved sensor; T_target_source."""
    T_gt = make_transform((2.0, -3.0, 8.0), (0.3, -0.2, 0.1))
    target = room(20000, seed=1)
    source = (room(20000, seed=2) - T_gt[:3, 3]) @ T_gt[:3, :3]
    return source, target, T_gt
