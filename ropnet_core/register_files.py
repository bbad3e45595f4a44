"""``ropnet-register``: register one point cloud file to another with the :class:`Registrar`.

``ropnet-register A B`` reads the source A and the target B (PLY, PCD, NPY or XYZ, by extension;
normals are used when the file has them), registers A to B and prints ``T_target_source`` (the
4x4 transform mapping A's points into B's frame), the fitness, the inlier RMSE, the calibrated
quality, whether the result is valid and, if not, why. ``--output`` writes A moved into B's
frame (normals turned too) in the format of its extension; ``--figure`` writes a PNG of both
clouds aligned, A coloured by its overlap score; ``--json`` writes the result; ``--explain`` prints
what every stage of the registrar did. ``--set NAME=VALUE`` changes a
:class:`~ropnet_core.registration.config.RegistrarConfig` field by its dotted name (values
parsed as YAML), ``--checkpoint`` the network's weights.

Every output is checked before the registration (extension, folder, never one of the inputs)
and written atomically, so a failed run leaves no partial file. Exit status: 0 (an invalid
registration included: it is reported, not an error), 1 on an error with a one-line message on
stderr, 2 on a usage error, 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np
import yaml

from ropnet_core.errors import DatasetError, InputError, RopnetError
from ropnet_core.io import cloud_format, read_cloud, write_cloud

if TYPE_CHECKING:
    from ropnet_core.preprocess import PreparedCloud
    from ropnet_core.registration import Registrar, Registration

__all__ = ['aligned_cloud', 'build_parser', 'main', 'result_summary']

_FIGURE_POINTS = 20000
"""At most this many points of each cloud are drawn in ``--figure`` (a random subset)."""


@dataclass(frozen=True)
class _InputCloud:
    """A cloud read from a file: ``cloud`` (N, 3) or (N, 6) float64 as stored, its path."""

    path: Path
    cloud: np.ndarray

    @property
    def finite(self) -> np.ndarray:
        """(N,) bool, the rows whose values are all finite (those the registrar keeps)."""
        return np.isfinite(self.cloud).all(axis=1)

    def describe(self) -> str:
        normals = 'with normals' if self.cloud.shape[1] == 6 else 'normals estimated'
        return f'{self.path} ({len(self.cloud)} points, {normals})'


def aligned_cloud(cloud: np.ndarray, T_target_source: np.ndarray) -> np.ndarray:
    """The source moved into the target frame.

    Args:
        cloud: (N, 3) source points or (N, 6) points and normals, source frame (m).
        T_target_source: (4, 4) rigid transform.

    Returns:
        (N, 3) or (N, 6) float64: ``R p + t`` and, for normals, ``R n``.
    """
    R, t = T_target_source[:3, :3], T_target_source[:3, 3]
    moved = cloud.astype(np.float64, copy=True)
    moved[:, :3] = cloud[:, :3] @ R.T + t
    if cloud.shape[1] == 6:
        moved[:, 3:] = cloud[:, 3:] @ R.T
    return moved


def result_summary(result: Registration, source: Path, target: Path) -> dict[str, Any]:
    """The JSON record of a registration (non-finite numbers as null).

    Args:
        result: the registration.
        source: the source file.
        target: the target file.
    """

    def number(value: float) -> float | None:
        return float(value) if math.isfinite(value) else None

    return {
        'source': str(source),
        'target': str(target),
        'T_target_source': np.asarray(result.T_target_source).tolist(),
        'fitness': number(result.fitness),
        'inlier_rmse_m': number(result.inlier_rmse),
        'valid': bool(result.valid),
        'reason': result.reason,
        'quality': None if result.quality is None else number(result.quality),
        'condition_ratio': number(result.condition_ratio),
        'start': result.start,
        'candidate': result.candidate,
        'T_coarse': np.asarray(result.T_coarse).tolist(),
        'timings_s': {name: number(value) for name, value in result.timings_s.items()},
    }


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``ropnet-register``."""
    parser = argparse.ArgumentParser(
        prog='ropnet-register',
        description='Register point cloud file A (source) to file B (target) with ROPNet and '
        'ICP; print T_target_source (A into B), fitness, inlier RMSE and validity.',
    )
    parser.add_argument(
        'source', type=Path, metavar='A', help='source cloud (.ply .pcd .npy .xyz)'
    )
    parser.add_argument('target', type=Path, metavar='B', help='target cloud, likewise')
    parser.add_argument(
        '--output',
        type=Path,
        default=None,
        metavar='ALIGNED',
        help='write A moved into the frame of B (format from the extension; never A or B)',
    )
    parser.add_argument('--explain', action='store_true', help="print the registrar's stage trace")
    parser.add_argument(
        '--figure',
        type=Path,
        default=None,
        metavar='PNG',
        help='write a picture of both clouds aligned, A coloured by its overlap score',
    )
    parser.add_argument(
        '--checkpoint',
        type=Path,
        default=None,
        metavar='CKPT',
        help='network checkpoint (default: network.checkpoint, else the packaged one)',
    )
    parser.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='NAME=VALUE',
        help='a RegistrarConfig field by dotted name, value as YAML (e.g. refine.max_iters=20); '
        'repeatable',
    )
    parser.add_argument(
        '--json',
        type=Path,
        default=None,
        metavar='OUT',
        help="write the result as JSON to this file ('-': standard output, the text then goes "
        'to stderr)',
    )
    return parser


def _overrides(parser: argparse.ArgumentParser, items: list[str]) -> dict[str, Any]:
    """``['a.b=1', 'c.d=[2, 3]']`` -> ``{'a.b': 1, 'c.d': [2, 3]}``; malformed: usage error."""
    overrides: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition('=')
        if not sep or not name.strip():
            parser.error(f'--set needs NAME=VALUE, got {item!r}')
        try:
            overrides[name.strip()] = yaml.safe_load(text)
        except yaml.YAMLError as err:
            parser.error(f'--set {name}: the value is not YAML: {str(err).splitlines()[0]}')
    return overrides


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _check_outputs(args: argparse.Namespace) -> None:
    """Refuse, before any work, an output that would overwrite an input or cannot be written.

    Raises:
        InputError: an output is A or B, two outputs are the same file, an extension is wrong,
            or an output's folder does not exist.
    """
    outputs = [
        (option, path)
        for option, path in (('--output', args.output), ('--figure', args.figure))
        if path is not None
    ]
    if args.json is not None and str(args.json) != '-':
        outputs.append(('--json', args.json))
    if args.output is not None:
        cloud_format(args.output)
    if args.figure is not None and args.figure.suffix.lower() != '.png':
        raise InputError(f'--figure {args.figure}: the picture is a PNG, name it *.png')
    for number, (option, path) in enumerate(outputs):
        for role, given in (('source A', args.source), ('target B', args.target)):
            if _same_file(path, given):
                raise InputError(f'{option} {path} is the {role}; refusing to overwrite an input')
        for other_option, other in outputs[:number]:
            if _same_file(path, other):
                raise InputError(f'{option} and {other_option} are the same file {path}')
        if path.is_dir():
            raise InputError(f'{option} {path} is a folder')
        if not path.resolve().parent.is_dir():
            raise InputError(f'{option} {path}: its folder {path.parent} does not exist')


def _read(role: str, path: Path, min_points: int) -> _InputCloud:
    """Read an input and refuse it early when the registrar could not use it.

    Raises:
        DatasetError: unreadable, or fewer than ``min_points`` finite points.
    """
    item = _InputCloud(path, read_cloud(path))
    usable = int(item.finite.sum())
    if len(item.cloud) and not usable:
        raise DatasetError(f'{path}: the {role} holds no finite point (all NaN or infinite)')
    if usable < min_points:
        raise DatasetError(
            f'{path}: the {role} has {usable} finite points, the registrar needs at least '
            f'{min_points} (preparation.min_points)'
        )
    return item


def _write_figure(
    path: Path, source: _InputCloud, target: _InputCloud, result: Registration
) -> None:
    """The overlap picture from the finite points (a fixed random subset of large clouds)."""
    from ropnet_core.plots import overlap_figure  # matplotlib only when a figure is asked for

    rng = np.random.default_rng(0)

    def subset(count: int) -> np.ndarray:
        if count <= _FIGURE_POINTS:
            return np.arange(count)
        return np.sort(rng.choice(count, _FIGURE_POINTS, replace=False))

    src_rows = np.flatnonzero(source.finite)
    src_rows = src_rows[subset(len(src_rows))]
    tgt = target.cloud[target.finite, :3]
    tgt = tgt[subset(len(tgt))]
    verdict = 'valid' if result.valid else f'invalid: {result.reason}'
    try:
        overlap_figure(
            source.cloud[src_rows, :3],
            tgt,
            result.T_target_source,
            np.clip(np.asarray(result.overlap_score, dtype=np.float64)[src_rows], 0.0, 1.0),
            path=path,
            title=f'{source.path.name} -> {target.path.name}: fitness {result.fitness:.3f}, '
            f'{verdict}',
        )
    except OSError as err:
        raise DatasetError(f'{path}: cannot write the figure: {err}') from err


def _write_json(path: Path, record: dict[str, Any]) -> None:
    from ropnet_core.atomic import atomic_open

    text = json.dumps(record, indent=2) + '\n'
    if str(path) == '-':
        sys.stdout.write(text)
        return
    try:
        with atomic_open(path, 'w') as handle:
            handle.write(text)
    except OSError as err:
        raise DatasetError(f'{path}: cannot write JSON: {err}') from err


def _quality(result: Registration) -> str:
    """The calibrated quality as printed: the probability of being within tolerance."""
    if result.quality is None:
        return '-'
    return f'{result.quality:.3f} (probability of being within tolerance)'


def _format_result(result: Registration, source: _InputCloud, target: _InputCloud) -> str:
    rows = '\n'.join(
        '  ' + ' '.join(f'{value:12.6f}' for value in row) for row in result.T_target_source
    )
    verdict = 'yes' if result.valid else 'no'
    return '\n'.join(
        [
            f'source   {source.describe()}',
            f'target   {target.describe()}',
            'T_target_source (source points into the target frame):',
            rows,
            f'fitness      {result.fitness:.4f}',
            f'inlier RMSE  {result.inlier_rmse:.6g} m',
            f'quality      {_quality(result)}',
            f'valid        {verdict}',
            f'reason       {result.reason or "-"}',
        ]
    )


def _prepare(registrar: Registrar, role: str, item: _InputCloud) -> tuple[PreparedCloud, float]:
    """(PreparedCloud, seconds); the registrar's refusal names the file."""
    tick = time.perf_counter()
    try:
        prepared = registrar.prepare(item.cloud)
    except InputError as err:
        raise InputError(f'{item.path}: the {role} cannot be registered: {err}') from err
    return prepared, time.perf_counter() - tick


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ropnet-register``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    overrides = _overrides(parser, args.set)
    try:
        from ropnet_core.registration import Registrar, config_from_dotted, format_trace

        if args.checkpoint is not None:
            overrides['network.checkpoint'] = str(args.checkpoint)
        config = config_from_dotted(overrides)
        _check_outputs(args)
        min_points = config.preparation.min_points
        source = _read('source', args.source, min_points)
        target = _read('target', args.target, min_points)

        registrar = Registrar(config)
        src, src_s = _prepare(registrar, 'source', source)
        tgt, tgt_s = _prepare(registrar, 'target', target)
        result = registrar.register(src, tgt)

        if args.output is not None:
            write_cloud(args.output, aligned_cloud(source.cloud, result.T_target_source))
        if args.figure is not None:
            _write_figure(args.figure, source, target, result)
        if args.json is not None:
            _write_json(args.json, result_summary(result, args.source, args.target))

        # With the JSON on standard output, the text goes to stderr so that stdout parses.
        text: TextIO = sys.stderr if str(args.json) == '-' else sys.stdout
        print(_format_result(result, source, target), file=text)
        if args.explain:
            print(
                f'\nprepare: source {1e3 * src_s:.1f} ms, target {1e3 * tgt_s:.1f} ms', file=text
            )
            print(format_trace(result), file=text)
        for option, path in (('aligned source', args.output), ('figure', args.figure)):
            if path is not None:
                print(f'{option} written to {path}', file=text)
    except RopnetError as err:
        message = ' '.join(str(err).split()) or type(err).__name__
        print(f'ropnet-register: error: {message}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('ropnet-register: interrupted', file=sys.stderr)
        return 130
    return 0


if __name__ == '__main__':
    sys.exit(main())
