"""The README's parameter table is the one generated from the node's parameter schema."""

from __future__ import annotations

from pathlib import Path

import pytest

from ropnet_ros import paramdoc
from ropnet_ros.params import PARAMETERS


def test_readme_table_matches_the_schema(repo_root: Path) -> None:
    readme = (repo_root / 'README.md').read_text(encoding='utf-8')
    assert paramdoc.table_in(readme) == paramdoc.parameter_table(), (
        'README.md parameter table is stale: run python -m ropnet_ros.paramdoc --write README.md'
    )


def test_table_has_one_row_per_parameter_in_order() -> None:
    rows = paramdoc.parameter_table().splitlines()[2:]
    assert [row.split('|')[1].strip().strip('`') for row in rows] == [p.name for p in PARAMETERS]


def test_table_cells_show_defaults_ranges_and_read_only() -> None:
    specs = {p.name: p for p in PARAMETERS}
    rows = {
        row.split('|')[1].strip().strip('`'): [cell.strip() for cell in row.split('|')[1:-1]]
        for row in paramdoc.parameter_table().splitlines()[2:]
    }
    _, default, allowed, read_only, _ = rows['qos.depth']
    assert (default, allowed, read_only) == ('`5`', '1 - 1000', 'yes')
    assert rows['checkpoint'][1] == "`''`"
    assert rows['publish_tf'][1] == '`true`'
    assert '`best_effort`' in rows['qos.reliability'][2]
    assert rows['odom_frame'][3] == ''
    for row_name, cells in rows.items():
        assert cells[4] == specs[row_name].description.replace('|', '\\|')


def test_check_and_write_round_trip(tmp_path: Path) -> None:
    document = tmp_path / 'doc.md'
    document.write_text(
        f'# Title\n\n{paramdoc.BEGIN_MARKER}\n| old |\n{paramdoc.END_MARKER}\n\nAfter.\n'
    )
    assert paramdoc.main(['--check', str(document)]) == 1
    assert paramdoc.main(['--write', str(document)]) == 0
    assert paramdoc.main(['--check', str(document)]) == 0
    text = document.read_text()
    assert text.startswith('# Title\n\n') and text.endswith(f'{paramdoc.END_MARKER}\n\nAfter.\n')
    assert paramdoc.table_in(text) == paramdoc.parameter_table()


@pytest.mark.parametrize(
    'body',
    ['no markers\n', f'{paramdoc.END_MARKER}\n{paramdoc.BEGIN_MARKER}\n'],
)
def test_missing_or_misplaced_markers_are_an_error(tmp_path: Path, body: str) -> None:
    document = tmp_path / 'doc.md'
    document.write_text(body)
    with pytest.raises(paramdoc.MarkerError):
        paramdoc.table_in(body)
    assert paramdoc.main(['--check', str(document)]) == 2
    assert document.read_text() == body
