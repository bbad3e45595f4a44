"""The package's public API: the names a user imports from ``ropnet_core`` and its example."""

from __future__ import annotations

import doctest
import subprocess
import sys

import pytest

import ropnet_core


@pytest.mark.parametrize('name', ropnet_core.__all__)
def test_every_exported_name_resolves(name: str) -> None:
    assert getattr(ropnet_core, name) is not None
    assert name in dir(ropnet_core)


def test_unknown_names_raise_attribute_error() -> None:
    with pytest.raises(AttributeError, match='no attribute'):
        ropnet_core.Registrr  # noqa: B018


def test_the_docstring_example_runs() -> None:
    result = doctest.testmod(ropnet_core, verbose=False)
    assert result.attempted >= 4
    assert result.failed == 0


def test_light_submodules_do_not_import_torch() -> None:
    code = 'import sys, ropnet_core, ropnet_core.errors; print("torch" in sys.modules)'
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == 'False'


def test_all_is_sorted_and_names_what_a_user_needs() -> None:
    assert ropnet_core.__all__ == sorted(ropnet_core.__all__)
    needed = {'Registrar', 'RegistrarConfig', 'Registration', 'ROPNet', 'load_model'}
    assert needed | {'PreparedCloud'} <= set(ropnet_core.__all__)
