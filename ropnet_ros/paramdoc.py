"""The node's parameter table in Markdown, generated from the schema of :mod:`ropnet_ros.params`.

The README holds the table between two HTML comment markers; this module writes it there or
checks that it is current::

    python -m ropnet_ros.paramdoc                    # print the table
    python -m ropnet_ros.paramdoc --check README.md  # exit 1 when the README's table is stale
    python -m ropnet_ros.paramdoc --write README.md  # replace the README's table
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from ropnet_ros.params import PARAMETERS, ParameterSpec

__all__ = [
    'BEGIN_MARKER',
    'END_MARKER',
    'MarkerError',
    'main',
    'parameter_table',
    'replace_table',
    'table_in',
]

BEGIN_MARKER = '<!-- BEGIN parameter table: python -m ropnet_ros.paramdoc --write README.md -->'
END_MARKER = '<!-- END parameter table -->'
HEADER = (
    '| Parameter | Default | Range | Read-only | Meaning |',
    '| --- | --- | --- | --- | --- |',
)


class MarkerError(ValueError):
    """A document lacks the table markers, or holds them out of order or more than once."""


def _value(value: bool | float | str) -> str:
    """A parameter value as it is written in a parameter YAML file."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return value if value else "''"
    return repr(value)


def _range(spec: ParameterSpec) -> str:
    """The allowed values of ``spec``: its choices, or its bounds, or nothing."""
    if spec.choices is not None:
        return ', '.join(f'`{choice}`' for choice in spec.choices)
    if spec.min_value is None and spec.max_value is None:
        return ''
    kind = type(spec.default)

    def bound(number: float | None) -> str:
        if number is None:
            return ''
        return str(int(number)) if kind is int else _value(float(number))

    return f'{bound(spec.min_value)} - {bound(spec.max_value)}'.strip()


def _cell(text: str) -> str:
    """``text`` safe inside a Markdown table cell."""
    return text.replace('|', '\\|').replace('\n', ' ')


def parameter_table(specs: Iterable[ParameterSpec] = PARAMETERS) -> str:
    """The Markdown table of ``specs`` (default: every node parameter), one row each, in order.

    Returns:
        The table's lines joined by newlines, with a final newline.
    """
    rows = list(HEADER)
    for spec in specs:
        cells = (
            f'`{spec.name}`',
            f'`{_value(spec.default)}`',
            _range(spec),
            'yes' if spec.read_only else '',
            spec.description,
        )
        rows.append('|' + '|'.join(f' {_cell(cell)} ' if cell else ' ' for cell in cells) + '|')
    return '\n'.join(rows) + '\n'


def _span(text: str) -> tuple[int, int]:
    """Start and end offsets of the text between the markers of ``text``."""
    if text.count(BEGIN_MARKER) != 1 or text.count(END_MARKER) != 1:
        raise MarkerError(f'expected one {BEGIN_MARKER!r} and one {END_MARKER!r}')
    start = text.index(BEGIN_MARKER) + len(BEGIN_MARKER)
    end = text.index(END_MARKER)
    if end < start:
        raise MarkerError(f'{END_MARKER!r} comes before {BEGIN_MARKER!r}')
    return start, end


def table_in(text: str) -> str:
    """The table between the markers of ``text``, without the blank lines around it."""
    start, end = _span(text)
    return text[start:end].strip('\n') + '\n'


def replace_table(text: str, table: str | None = None) -> str:
    """``text`` with the part between its markers replaced by ``table`` (default: generated)."""
    start, end = _span(text)
    table = parameter_table() if table is None else table
    return text[:start] + '\n' + table + text[end:]


def main(argv: Sequence[str] | None = None) -> int:
    """Print, check or write the parameter table; returns the exit status (0, 1 stale, 2 error)."""
    parser = argparse.ArgumentParser(
        prog='python -m ropnet_ros.paramdoc', description=__doc__.splitlines()[0]
    )
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument('--check', metavar='FILE', type=Path, help='exit 1 when its table is stale')
    mode.add_argument('--write', metavar='FILE', type=Path, help='replace its table')
    args = parser.parse_args(argv)
    path = args.check or args.write
    if path is None:
        sys.stdout.write(parameter_table())
        return 0
    try:
        text = path.read_text(encoding='utf-8')
        updated = replace_table(text)
    except (OSError, MarkerError) as err:
        print(f'paramdoc: {path}: {err}', file=sys.stderr)
        return 2
    if args.check:
        if updated != text:
            print(
                f'paramdoc: the parameter table of {path} differs from ropnet_ros/params.py; '
                f'run python -m ropnet_ros.paramdoc --write {path}',
                file=sys.stderr,
            )
            return 1
        return 0
    if updated != text:
        path.write_text(updated, encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
