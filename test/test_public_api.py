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


def test_the_readme_example_runs(tmp_path, monkeypatch) -> None:
    import re
    from pathlib import Path

    import numpy as np

    readme = (Path(__file__).resolve().parents[1] / 'README.md').read_text()
    (example,) = [
        block
        for block in re.findall(r'```python\n(.*?)```', readme, re.DOTALL)
        if 'Registrar' in block
    ]
    rng = np.random.default_rng(0)
    scan = rng.normal(size=(3000, 3)) * (1.0, 0.6, 0.3)
    np.save(tmp_path / 'scan_0.npy', scan)
    np.save(tmp_path / 'scan_1.npy', scan + (0.01, 0.0, 0.0))
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {}
    exec(compile(example, 'README.md', 'exec'), namespace)  # noqa: S102
    assert namespace['result'].valid
    # scan_1 is scan_0 moved by +1 cm in x, so T maps it back by -1 cm.
    np.testing.assert_allclose(namespace['T'][:3, 3], (-0.01, 0.0, 0.0), atol=1e-3)
