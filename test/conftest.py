"""Shared pytest fixtures."""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
import torch
from icp_double import IcpRegistrar, make_transform
from node_harness import Harness, RecordingBroadcaster
from rclpy.context import Context
from rclpy.parameter import Parameter
from synthetic_scenes import SMALL_MODEL, room
from tiny_training import write_tiny_dataset

from ropnet_core.model import ROPNet
from ropnet_ros.register_node import RegisterNode


@pytest.fixture(scope='session')
def repo_root() -> Path:
    """The repository root (the folder holding ``setup.py`` and ``package.xml``)."""
    return Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny six-shape dataset of ``tiny_training``, written once per module."""
    return write_tiny_dataset(tmp_path_factory.mktemp('tiny_modelnet'))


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


# register_node in-process -------------------------------------------------------------------

_namespaces = itertools.count()


@pytest.fixture(scope='module')
def context() -> Iterator[Context]:
    """An rclpy context of its own for the module, on a private domain."""
    ctx = Context()
    # A private domain keeps other processes' /diagnostics out of these tests.
    rclpy.init(context=ctx, domain_id=100 + os.getpid() % 100)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.fixture
def make_harness(context: Context) -> Iterator[Callable[..., Harness]]:
    """Builds register_nodes (an ICP registrar and a recording broadcaster unless given), each
    in a namespace of its own with a :class:`Harness`; closes them after the test."""
    harnesses: list[Harness] = []

    def make(
        registrar: Any = None, parameters: dict[str, Any] | None = None, **kwargs: Any
    ) -> Harness:
        overrides = [Parameter(k, value=v) for k, v in (parameters or {}).items()]
        kwargs.setdefault('tf_broadcaster', RecordingBroadcaster())
        node = RegisterNode(
            IcpRegistrar() if registrar is None else registrar,
            context=context,
            namespace=f'/t{next(_namespaces)}',
            parameter_overrides=overrides,
            **kwargs,
        )
        harnesses.append(Harness(context, node))
        return harnesses[-1]

    yield make
    for harness in harnesses:
        harness.close()
