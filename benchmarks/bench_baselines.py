"""Classical baselines on a pairs file: Open3D point-to-plane ICP, FGR and RANSAC on FPFH.

Every method starts from the identity and is scored with the paper's metrics
(``ropnet_core.metrics.registration_errors`` + ``summarise``), beside the wall time per pair
(FPFH features of both clouds included for FGR and RANSAC).

Parameters are lengths in the unit of the points. The defaults suit objects normalised into the
unit sphere with about 1024 points per shape (the ModelNet40 / procedural pairs): they follow
Open3D's global-registration tutorial ratios for a nominal point spacing ``v`` = 0.05
(normal radius 2v, FPFH radius 5v with at most 100 neighbours, RANSAC inlier distance 1.5v,
FGR final kernel 0.5v), and ICP from the identity gates correspondences at 4v = 0.2 so that
they can reach across the initial misalignment. The pairs' own normals are used where the file
has them (as the network gets them); otherwise they are estimated (radius 2v, 30 neighbours).

    OMP_NUM_THREADS=1 python benchmarks/bench_baselines.py --pairs pairs.npz \\
        --output-dir OUT [--methods icp,fgr,ransac_fpfh] [--count N]

``--output-dir`` receives ``METHOD.npz`` (``T_pred`` (P, 4, 4), ``time_s`` (P,), the layout of
``ropnet-eval --output``), ``results.md`` (the table) and ``results.json``. Needs ``open3d``
(``pip install -e '.[benchmark]'``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch

from ropnet_core.atomic import atomic_open
from ropnet_core.data.pairs import PairsFile, load_pairs
from ropnet_core.errors import InputError, RopnetError
from ropnet_core.evaluate import write_predictions
from ropnet_core.inference import Predictions
from ropnet_core.metrics import registration_errors, summarise

__all__ = [
    'METHODS',
    'Open3DBaselines',
    'Open3DParams',
    'load_open3d',
    'main',
    'markdown_table',
    'run_method',
]

METHODS = ('icp', 'fgr', 'ransac_fpfh')


def load_open3d() -> ModuleType:
    """Import open3d, or raise ImportError saying what failed and how to install it."""
    try:
        import open3d
    except ImportError as err:  # also OSError-like failures of its shared libraries
        raise ImportError(
            f'open3d cannot be imported ({type(err).__name__}: {err}); install '
            f"it with pip install -e '.[benchmark]' (Debian needs libusb-1.0-0)"
        ) from err
    return open3d


@dataclass(frozen=True)
class Open3DParams:
    """Open3D baseline parameters; lengths in the unit of the points (see the module doc)."""

    normal_radius: float = 0.1
    """Normal estimation radius, used only for clouds without normals."""
    normal_max_nn: int = 30
    fpfh_radius: float = 0.25
    fpfh_max_nn: int = 100
    ransac_max_corr: float = 0.075
    """RANSAC inlier distance (and that of its distance checker)."""
    ransac_edge_ratio: float = 0.9
    """Edge-length checker: corresponding edges must agree within this ratio."""
    ransac_max_iters: int = 100_000
    ransac_confidence: float = 0.999
    fgr_max_corr: float = 0.025
    """FGR's final robust-kernel scale (absolute; graduated from 1.0 down to it)."""
    fgr_iters: int = 64
    icp_max_corr: float = 0.2
    """ICP correspondence gate."""
    icp_max_iters: int = 100
    seed: int = 0
    """Seed of Open3D's RANSAC sampling."""


class Open3DBaselines:
    """Open3D registration methods on numpy clouds; every ``T`` maps source into target.

    Args:
        params: the parameters.

    Raises:
        ImportError: open3d is missing or broken (the message says what failed).
    """

    def __init__(self, params: Open3DParams | None = None) -> None:
        self.o3d = load_open3d()
        self.params = params or Open3DParams()
        self.o3d.utility.random.seed(self.params.seed)
        self.o3d.utility.set_verbosity_level(self.o3d.utility.VerbosityLevel.Error)

    def cloud(self, points: np.ndarray, normals: np.ndarray | None = None) -> Any:
        """An Open3D cloud of (N, 3) points with (N, 3) normals (estimated when None)."""
        cloud = self.o3d.geometry.PointCloud()
        cloud.points = self.o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
        if normals is None:
            cloud.estimate_normals(
                self.o3d.geometry.KDTreeSearchParamHybrid(
                    radius=self.params.normal_radius, max_nn=self.params.normal_max_nn
                )
            )
        else:
            cloud.normals = self.o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
        return cloud

    def fpfh(self, cloud: Any) -> Any:
        """FPFH features (33, N) of a cloud with normals."""
        return self.o3d.pipelines.registration.compute_fpfh_feature(
            cloud,
            self.o3d.geometry.KDTreeSearchParamHybrid(
                radius=self.params.fpfh_radius, max_nn=self.params.fpfh_max_nn
            ),
        )

    def _features(self, cloud: Any, features: Any | None) -> Any:
        return self.fpfh(cloud) if features is None else features

    def icp(self, source: Any, target: Any, init: np.ndarray | None = None) -> np.ndarray:
        """Point-to-plane ICP from ``init`` (identity by default); (4, 4) float64."""
        reg = self.o3d.pipelines.registration
        result = reg.registration_icp(
            source,
            target,
            self.params.icp_max_corr,
            np.eye(4) if init is None else init,
            reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=self.params.icp_max_iters),
        )
        return np.asarray(result.transformation, dtype=np.float64)

    def fgr(
        self,
        source: Any,
        target: Any,
        source_fpfh: Any | None = None,
        target_fpfh: Any | None = None,
    ) -> np.ndarray:
        """Fast Global Registration on FPFH matches (computed when not given)."""
        reg = self.o3d.pipelines.registration
        option = reg.FastGlobalRegistrationOption(
            use_absolute_scale=True,
            decrease_mu=True,
            maximum_correspondence_distance=self.params.fgr_max_corr,
            iteration_number=self.params.fgr_iters,
        )
        result = reg.registration_fgr_based_on_feature_matching(
            source,
            target,
            self._features(source, source_fpfh),
            self._features(target, target_fpfh),
            option,
        )
        return np.asarray(result.transformation, dtype=np.float64)

    def ransac_fpfh(
        self,
        source: Any,
        target: Any,
        source_fpfh: Any | None = None,
        target_fpfh: Any | None = None,
    ) -> np.ndarray:
        """RANSAC (3-point, edge-length and distance checkers) on FPFH matches."""
        reg = self.o3d.pipelines.registration
        p = self.params
        result = reg.registration_ransac_based_on_feature_matching(
            source,
            target,
            self._features(source, source_fpfh),
            self._features(target, target_fpfh),
            False,
            p.ransac_max_corr,
            reg.TransformationEstimationPointToPoint(False),
            3,
            [
                reg.CorrespondenceCheckerBasedOnEdgeLength(p.ransac_edge_ratio),
                reg.CorrespondenceCheckerBasedOnDistance(p.ransac_max_corr),
            ],
            reg.RANSACConvergenceCriteria(p.ransac_max_iters, p.ransac_confidence),
        )
        return np.asarray(result.transformation, dtype=np.float64)

    def method(self, name: str) -> Callable[[Any, Any], np.ndarray]:
        """The registration function called ``name`` (one of :data:`METHODS`)."""
        if name not in METHODS:
            raise InputError(f'unknown method {name!r}; choose from {METHODS}')
        return getattr(self, name)


def run_method(baselines: Open3DBaselines, name: str, pairs: PairsFile) -> Predictions:
    """Register every pair with one method; the time covers normals, features and solver."""
    register = baselines.method(name)
    T_pred = np.empty((len(pairs), 4, 4))
    time_s = np.empty(len(pairs))
    for i in range(len(pairs)):
        start = time.perf_counter()
        source = baselines.cloud(
            pairs.src[i], None if pairs.src_normals is None else pairs.src_normals[i]
        )
        target = baselines.cloud(
            pairs.tgt[i], None if pairs.tgt_normals is None else pairs.tgt_normals[i]
        )
        T_pred[i] = register(source, target)
        time_s[i] = time.perf_counter() - start
    return Predictions(
        T_pred=T_pred,
        time_s=time_s,
        T_gt=None if pairs.T_gt is None else pairs.T_gt.astype(np.float64),
    )


def markdown_table(summaries: dict[str, dict[str, float]], title: str) -> str:
    """One row per method: the paper's means, medians, recalls and the time per pair."""
    lines = [
        f'**{title}**',
        '',
        (
            '| method | Error(R) deg | Error(t) | MAE(R) deg | MAE(t) | median Error(R) '
            '| median Error(t) | recall < 1 deg | recall < 5 deg '
            '| time/pair ms (mean / median) |'
        ),
        '|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|',
    ]
    for name, s in summaries.items():
        lines.append(
            f'| {name} | {s["error_r_mean"]:.3f} | {s["error_t_mean"]:.4f} | '
            f'{s["mae_r_mean"]:.3f} | {s["mae_t_mean"]:.4f} | {s["error_r_median"]:.3f} | '
            f'{s["error_t_median"]:.4f} | {100 * s["recall_1deg"]:.1f} % | '
            f'{100 * s["recall_5deg"]:.1f} % | {1e3 * s["time_s_mean"]:.1f} / '
            f'{1e3 * s["time_s_median"]:.1f} |'
        )
    return '\n'.join(lines) + '\n'


def _write_text(path: Path, text: str) -> None:
    with atomic_open(path, 'w') as handle:
        handle.write(text)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description='Open3D ICP, FGR and RANSAC-FPFH on a pairs file, with the paper metrics.'
    )
    parser.add_argument(
        '--pairs',
        type=Path,
        required=True,
        help='pairs NPZ with T_gt (ropnet-make-pairs writes them)',
    )
    parser.add_argument(
        '--output-dir',
        type=Path,
        default=None,
        help='write METHOD.npz, results.md and results.json here',
    )
    parser.add_argument(
        '--methods',
        default=','.join(METHODS),
        help=f'comma-separated subset of {",".join(METHODS)}',
    )
    parser.add_argument('--count', type=int, default=None, help='only the first N pairs')
    parser.add_argument(
        '--threads',
        type=int,
        default=1,
        help='OpenMP/torch threads (set before open3d loads; default 1)',
    )
    return parser


def checked_methods(args: argparse.Namespace) -> list[str] | None:
    """The methods of ``--methods``; None, with the error on stderr, where an argument is
    wrong."""
    methods = [m.strip() for m in args.methods.split(',') if m.strip()]
    unknown = sorted(set(methods) - set(METHODS))
    if unknown or not methods:
        print(
            f'bench_baselines: error: unknown methods {unknown}; choose from {METHODS}',
            file=sys.stderr,
        )
        return None
    if args.count is not None and args.count < 1:
        print('bench_baselines: error: --count must be >= 1', file=sys.stderr)
        return None
    return methods


def load_inputs(args: argparse.Namespace) -> tuple[PairsFile, Open3DBaselines] | None:
    """The pairs (the first ``--count``) and Open3D's baselines; None, with the error on
    stderr, where either cannot be had."""
    try:
        pairs = load_pairs(args.pairs)
        if pairs.T_gt is None:
            raise RopnetError(f'{args.pairs}: has no T_gt, so nothing can be scored')
        if args.count is not None:
            pairs = PairsFile(
                **{
                    k: None if v is None else v[: args.count]
                    for k, v in dataclasses.asdict(pairs).items()
                }
            )
        baselines = Open3DBaselines()
    except (RopnetError, ImportError) as err:
        print(f'bench_baselines: error: {err}', file=sys.stderr)
        return None
    return pairs, baselines


def score_methods(
    baselines: Open3DBaselines, methods: list[str], pairs: PairsFile
) -> tuple[dict[str, dict[str, float]], dict[str, Predictions]]:
    """Every method on every pair; its summary with the paper's metrics, and its predictions."""
    summaries: dict[str, dict[str, float]] = {}
    predictions: dict[str, Predictions] = {}
    for name in methods:
        predictions[name] = run_method(baselines, name, pairs)
        errors = registration_errors(
            torch.from_numpy(predictions[name].T_pred), torch.from_numpy(predictions[name].T_gt)
        )
        summaries[name] = summarise(errors) | {
            'time_s_mean': float(predictions[name].time_s.mean()),
            'time_s_median': float(np.median(predictions[name].time_s)),
        }
    return summaries, predictions


def write_outputs(
    args: argparse.Namespace,
    pairs: PairsFile,
    baselines: Open3DBaselines,
    params: dict[str, Any],
    summaries: dict[str, dict[str, float]],
    predictions: dict[str, Predictions],
    table: str,
) -> None:
    """METHOD.npz, results.md and results.json in ``--output-dir``."""
    args.output_dir.mkdir(parents=True, exist_ok=True)
    for name, prediction in predictions.items():
        write_predictions(args.output_dir / f'{name}.npz', prediction)
    _write_text(args.output_dir / 'results.md', table)
    _write_text(
        args.output_dir / 'results.json',
        json.dumps(
            {
                'pairs': str(args.pairs),
                'count': len(pairs),
                'threads': args.threads,
                'open3d': baselines.o3d.__version__,
                'parameters': params,
                'summaries': summaries,
            },
            indent=2,
        )
        + '\n',
    )
    print(
        f'wrote {", ".join(f"{n}.npz" for n in predictions)}, results.md and '
        f'results.json to {args.output_dir}'
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    methods = checked_methods(args)
    if methods is None:
        return 2
    # Open3D reads OMP_NUM_THREADS when it loads, which is below.
    os.environ['OMP_NUM_THREADS'] = str(args.threads)
    torch.set_num_threads(args.threads)
    inputs = load_inputs(args)
    if inputs is None:
        return 2
    pairs, baselines = inputs
    params = dataclasses.asdict(baselines.params)
    print(
        f'{len(pairs)} pairs from {args.pairs}; open3d {baselines.o3d.__version__}, '
        f'{args.threads} thread(s); normals: '
        f'{"from the file" if pairs.src_normals is not None else "estimated"}'
    )
    print('parameters: ' + ', '.join(f'{k}={v}' for k, v in params.items()))
    summaries, predictions = score_methods(baselines, methods, pairs)
    table = markdown_table(
        summaries,
        f'{args.pairs.name}: {len(pairs)} pairs, from identity, '
        f'open3d {baselines.o3d.__version__}, '
        f'{args.threads} thread(s)',
    )
    print(table)
    if args.output_dir is not None:
        write_outputs(args, pairs, baselines, params, summaries, predictions, table)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
