"""The repository describes the product, not the work on it.

Documents, configs, comments and tests speak of versions, dates, commands and measurements. They
never name work sessions, issue numbers, one machine's run folders or absolute paths of one
machine: history belongs in git. This test lists every such line of the tracked text files.

The patterns are assembled from pieces so that this file does not match them itself.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

TEXT_SUFFIXES = ('md', 'py', 'yaml', 'yml', 'sh', 'xml', 'cfg', 'toml')

_NUMBER = r'[\s_-]*#?\d+'
_SLASH = '/'
_ABSOLUTE = r'(?<![\w.~/-])' + _SLASH + '(?:{})' + _SLASH
FORBIDDEN: dict[str, re.Pattern[str]] = {
    'work session': re.compile(r'\b' + 'sess' + r'ions?' + _NUMBER, re.IGNORECASE),
    'issue number': re.compile(r'\b' + 'iss' + r'ues?' + _NUMBER, re.IGNORECASE),
    "one machine's run folder": re.compile(r'\b' + 'runs' + _SLASH + r's\d+', re.IGNORECASE),
    'temporary path': re.compile(_ABSOLUTE.format('t' + 'mp'), re.IGNORECASE),
    'absolute path of one machine': re.compile(
        _ABSOLUTE.format('|'.join(('wo' + 'rk', 'ro' + 'ot', 'ho' + 'me'))), re.IGNORECASE
    ),
}


def offending_lines(text: str) -> list[tuple[int, str, str]]:
    """``(line number, what, line)`` of every line of ``text`` that matches a forbidden pattern."""
    found = []
    for number, line in enumerate(text.splitlines(), start=1):
        for what, pattern in FORBIDDEN.items():
            if pattern.search(line):
                found.append((number, what, line.strip()))
                break
    return found


def tracked_text_files(repo_root: Path) -> list[Path]:
    """The tracked files of ``repo_root`` whose suffix is in ``TEXT_SUFFIXES``, as they are now."""
    if shutil.which('git') is None or not (repo_root / '.git').exists():
        pytest.skip('not a git work tree: no list of tracked files')
    listed = subprocess.run(
        ['git', 'ls-files', '-z', '--', *(f'*.{suffix}' for suffix in TEXT_SUFFIXES)],
        cwd=repo_root,
        capture_output=True,
        check=True,
    )
    names = filter(None, listed.stdout.decode().split('\0'))
    return [repo_root / name for name in names if (repo_root / name).is_file()]


def test_no_diary_lines_in_tracked_text_files(repo_root: Path) -> None:
    offenders = []
    for path in tracked_text_files(repo_root):
        text = path.read_text(encoding='utf-8', errors='replace')
        for number, what, line in offending_lines(text):
            offenders.append(f'{path.relative_to(repo_root)}:{number}: {what}: {line[:120]}')
    assert not offenders, (
        f'{len(offenders)} lines speak of the work instead of the product (state versions, '
        'dates, commands and measurements; history belongs in git):\n' + '\n'.join(offenders)
    )


_LINK = re.compile(r'\[[^\]]*\]\(([^)\s]+)\)')


def test_relative_links_of_tracked_documents_exist(repo_root: Path) -> None:
    broken = []
    for path in tracked_text_files(repo_root):
        if path.suffix != '.md':
            continue
        for number, line in enumerate(path.read_text(encoding='utf-8').splitlines(), start=1):
            for target in _LINK.findall(line):
                if '://' in target or target.startswith(('#', 'mailto:')):
                    continue
                if not (path.parent / target.split('#', 1)[0]).exists():
                    broken.append(f'{path.relative_to(repo_root)}:{number}: {target}')
    assert not broken, 'links to files that do not exist:\n' + '\n'.join(broken)


@pytest.mark.parametrize(
    'line',
    [
        'the ' + 'Session' + ' 20 weights',
        'in ' + 'sess' + 'ions 15 and 16',
        'the ' + 'session' + '-21 cycle',
        'see ' + 'Issue' + ' 4',
        'fixes ' + 'iss' + 'ue #12',
        'ISS' + 'UES 3 and 5',
        '--run-dir ' + 'runs' + '/s23/it2',
        'pairs in ' + _SLASH + 'tmp' + _SLASH + 'pairs_TO.npz',
        '`' + _SLASH + 'work' + _SLASH + 'benchvenv/bin/python`',
        'cd ' + _SLASH + 'root' + _SLASH + 'x',
        '(' + _SLASH + 'home' + _SLASH + 'user/data)',
    ],
)
def test_patterns_catch_diary_lines(line: str) -> None:
    assert offending_lines(line), line


@pytest.mark.parametrize(
    'line',
    [
        'a session of training, resumed with --resume',
        'the issues of partial scans',
        'runs/compact/best.pt and runs/gpu',
        'tmp_path / "bag"; $OUT/tmp/x; ~/.cache/ropnet',
        'homework/a, framework/b, src/home/c',
    ],
)
def test_patterns_leave_product_text_alone(line: str) -> None:
    assert not offending_lines(line), line
