#!/usr/bin/env python3
"""Bootstrap for a fresh machine that has only python3 (stdlib only).

Usage:
    python3 dev.py demo [args...]   replay a simulated sequence through the packaged model
    python3 dev.py test [args...]   run the test suite (arguments go to pytest)

Creates ``.venv`` when it is missing and (re)installs the package into it with
``pip install -e .[ros,test,lidar]`` whenever the venv is new or the packaging files changed,
then runs the command inside the venv and returns its exit code.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / '.venv'
BIN = VENV / ('Scripts' if os.name == 'nt' else 'bin')
STAMP = VENV / '.ropnet-install-stamp'
PACKAGING_FILES = ('setup.py', 'setup.cfg', 'package.xml')
USAGE = 'usage: python3 dev.py {demo|test} [args...]'


def log(message: str) -> None:
    """Print a progress line, marked as coming from this script."""
    print(f'[dev.py] {message}', flush=True)


def packaging_hash() -> str:
    """SHA-256 over the files that decide what ``pip install`` does."""
    digest = hashlib.sha256()
    for name in PACKAGING_FILES:
        path = ROOT / name
        digest.update(name.encode())
        digest.update(path.read_bytes() if path.exists() else b'')
    return digest.hexdigest()


def ensure_venv() -> None:
    """Create the venv and install the package unless the stamp says it is up to date."""
    if not (BIN / 'python').exists():
        log(f'creating virtual environment {VENV}')
        venv.EnvBuilder(with_pip=True).create(VENV)
    wanted = packaging_hash()
    if STAMP.exists() and STAMP.read_text().strip() == wanted:
        return
    log(
        'installing the package: pip install -e .[ros,test,lidar] (first run or packaging changed)'
    )
    command = [str(BIN / 'python'), '-m', 'pip', 'install', '-e', '.[ros,test,lidar]']
    if subprocess.run(command, cwd=ROOT, check=False).returncode != 0:
        sys.exit(
            f'[dev.py] error: `{" ".join(command)}` failed (see pip output above); '
            'fix it and run dev.py again'
        )
    STAMP.write_text(wanted + '\n')


def main(argv: list[str]) -> int:
    """Run ``demo`` or ``test`` inside the venv; returns the command's exit code."""
    if not argv or argv[0] not in ('demo', 'test'):
        print(USAGE, file=sys.stderr)
        return 2
    ensure_venv()
    if argv[0] == 'demo':
        command = [str(BIN / 'ropnet-demo'), *argv[1:]]
    else:
        command = [str(BIN / 'python'), '-m', 'pytest', *argv[1:]]
    log('running ' + ' '.join(command))
    return subprocess.run(command, cwd=ROOT, check=False).returncode


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
