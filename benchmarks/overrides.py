"""``NAME=VALUE`` command-line overrides shared by the benchmark scripts (imported as a plain
module, like ``timing``)."""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from typing import Any

import yaml


def parse_overrides(
    parser: argparse.ArgumentParser,
    option: str,
    items: Iterable[str],
    reserved: dict[str, str] | None = None,
) -> dict[str, Any]:
    """``['a=1', 'b=[2, 3]']`` -> ``{'a': 1, 'b': [2, 3]}`` (values parsed as YAML).

    A malformed item, or a name in ``reserved`` (name -> why the script sets it itself), ends
    the script through ``parser.error`` (exit status 2).
    """
    overrides: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition('=')
        if not sep or not name:
            parser.error(f'{option} needs NAME=VALUE, got {item!r}')
        if reserved and name in reserved:
            parser.error(f'{option} {name} is set by this script ({reserved[name]})')
        overrides[name] = yaml.safe_load(value)
    return overrides
