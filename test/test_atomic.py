"""atomic_open: the destination is replaced whole or not at all."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from ropnet_core.atomic import atomic_open


def test_writes_whole_file_with_usual_permissions(tmp_path: Path) -> None:
    path = tmp_path / 'out.txt'
    with atomic_open(path, 'w') as handle:
        handle.write('hello')
    assert path.read_text(encoding='utf-8') == 'hello'
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ['out.txt']


def test_failure_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / 'out.bin'
    path.write_bytes(b'old')
    with pytest.raises(OSError, match='disk full'), atomic_open(path) as handle:
        handle.write(b'partial')
        raise OSError(28, 'disk full')
    assert path.read_bytes() == b'old'
    assert [p.name for p in tmp_path.iterdir()] == ['out.bin']


def test_missing_folder_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError), atomic_open(tmp_path / 'no' / 'out.bin'):
        pass
