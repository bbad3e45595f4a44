"""Atomic file writes: a crash or a full disk never leaves a half-written file at the path."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

__all__ = ['atomic_open']


@contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = 'wb') -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success it is synced and renamed onto ``path``.

    On any exception the temporary file is removed and the exception propagates; an existing
    file at ``path`` is left untouched. The new file gets the usual permissions under the
    current umask (``mkstemp`` alone would make it 0600).

    Args:
        path: destination; its folder must exist.
        mode: ``'wb'`` or ``'w'`` (text, UTF-8).
    """
    path = Path(path)
    fd, temporary = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        encoding = None if 'b' in mode else 'utf-8'
        with os.fdopen(fd, mode, encoding=encoding) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)
