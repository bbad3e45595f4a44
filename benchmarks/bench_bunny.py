"""ROPNet on real range scans: the Stanford bunny (evaluation only, nothing is tuned on it).

Data (``--data``, default ``DEFAULT_DATA``): the ten Cyberware scans (ASCII PLY) and
``bun.conf``, whose lines ``bmesh FILE tx ty tz qx qy qz qw`` place each scan in the world as
``p_world = R(q)^T p + t`` (q in x, y, z, w order). The script checks that convention at start:
under it overlapping scans (bun000, bun045) coincide, under ``R(q) p + t`` they do not, and it
stops if that ever reverses.

For every ordered pair of scans whose ground-truth relative rotation is at most
``--max-angle`` degrees, the source scan is registered to the target with
``ropnet_core.registration.Registrar`` twice, network alone (``refine.enabled=False``) and
network + refinement (the default config), and, when open3d imports, with Open3D's RANSAC on FPFH
features (``benchmarks/bench_baselines.py``) on the same dense clouds the registrar prepared.
Per pair it prints the GT rotation angle, Error(R) (deg), Error(t) (mm and % of the bunny's
size, the bounding-box diagonal of all scans merged in the world), the fitness (inlier fraction
within one voxel after alignment), validity and the time from raw clouds (preparing both clouds
plus registration); then means and medians.

Normals (``--normals``): the registrar's PCA normals of the dense clouds, oriented towards the
scanner (``scanner``, default), which looks down -z in every scan's own frame (each scan is a
surface patch that bulges towards +z, and its PCA normals are mostly along z), or away from each
scan's centroid (``outward``, the registrar's rule for objects).

    python benchmarks/bench_bunny.py [--checkpoint PATH] [--json OUT] [--max-angle 60]
        [--set NAME=VALUE ...]

``--set`` changes a ``RegistrarConfig`` field of both runs, by its dotted name and a YAML value
(``--set features.enabled=false``), e.g. to compare the refinement with and without one of its
stages on the same scans.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from overrides import parse_overrides
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ropnet_core.checkpoint import default_checkpoint_path, load_model
from ropnet_core.errors import DatasetError, RopnetError
from ropnet_core.io import read_ply
from ropnet_core.metrics import registration_errors
from ropnet_core.preprocess import PreparedCloud
from ropnet_core.refine import alignment_quality
from ropnet_core.registration import Registrar
from ropnet_core.registration.config import RegistrarConfig, config_from_dotted, replace_dotted

__all__ = ['BunnyPair', 'check_convention', 'load_bunny', 'main', 'read_poses']

DEFAULT_DATA = Path(
    os.environ.get('ROPNET_BUNNY_DIR')
    or Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'stanford-bunny'
)
"""``$ROPNET_BUNNY_DIR``, else ``shared/data/stanford-bunny`` beside the repository."""


@dataclass(frozen=True)
class BunnyPair:
    """One registration problem: move ``source`` into ``target``."""

    source: str
    target: str
    T_gt: np.ndarray
    """(4, 4) ground-truth ``T_target_source`` (m)."""
    angle_deg: float
    """Rotation angle of ``T_gt``."""


def read_poses(conf: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Scan name -> (t (3,), R(q) (3, 3)) from the ``bmesh`` lines of a scanalyze .conf file.

    Raises:
        DatasetError: the file is missing or a bmesh line is malformed.
    """
    try:
        lines = conf.read_text().splitlines()
    except OSError as err:
        raise DatasetError(f'{conf}: cannot read ({err})') from err
    poses = {}
    for number, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields or fields[0] != 'bmesh':
            continue
        try:
            values = np.array(fields[2:9], dtype=np.float64)
        except ValueError as err:
            raise DatasetError(f'{conf}:{number}: non-numeric bmesh line {line!r}') from err
        if len(fields) != 9 or not np.isfinite(values).all():
            raise DatasetError(f'{conf}:{number}: expected "bmesh FILE tx ty tz qx qy qz qw"')
        poses[Path(fields[1]).stem] = (values[:3], Rotation.from_quat(values[3:]).as_matrix())
    if not poses:
        raise DatasetError(f'{conf}: holds no bmesh lines')
    return poses


def world_pose(t: np.ndarray, R: np.ndarray, transpose: bool = True) -> np.ndarray:
    """(4, 4) ``T_world_scan``: ``p_world = R^T p + t`` (``transpose``) or ``R p + t``."""
    T = np.eye(4)
    T[:3, :3] = R.T if transpose else R
    T[:3, 3] = t
    return T


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def check_convention(
    clouds: dict[str, np.ndarray],
    poses: dict[str, tuple[np.ndarray, np.ndarray]],
    pair: tuple[str, str] = ('bun045', 'bun000'),
) -> dict[str, float]:
    """Median nearest-neighbour distance (m) between two overlapping scans in the world under
    both conventions.

    Raises:
        DatasetError: ``R(q) p + t`` aligns the scans better than ``R(q)^T p + t``.
    """
    source, target = pair
    out = {}
    for name, transpose in (('R^T p + t', True), ('R p + t', False)):
        tree = cKDTree(apply(world_pose(*poses[target], transpose), clouds[target]))
        distance, _ = tree.query(apply(world_pose(*poses[source], transpose), clouds[source]))
        out[name] = float(np.median(distance))
    if out['R^T p + t'] >= out['R p + t']:
        raise DatasetError(
            f'bun.conf convention check failed: median NN distance of {source} '
            f'to {target} is {out["R^T p + t"]:.4g} m under R^T p + t and '
            f'{out["R p + t"]:.4g} m under R p + t'
        )
    return out


def load_bunny(
    root: Path, max_angle_deg: float
) -> tuple[dict[str, np.ndarray], list[BunnyPair], dict[str, float], float]:
    """Scans, the ordered pairs within ``max_angle_deg``, the convention check, and the
    bunny's size (bounding-box diagonal of all scans in the world, m)."""
    poses = read_poses(root / 'bun.conf')
    clouds = {name: read_ply(root / f'{name}.ply').points for name in poses}
    convention = check_convention(clouds, poses)
    T_world = {name: world_pose(*pose) for name, pose in poses.items()}
    merged = np.concatenate([apply(T_world[name], cloud) for name, cloud in clouds.items()])
    size = float(np.linalg.norm(merged.max(axis=0) - merged.min(axis=0)))
    pairs = []
    for source in poses:
        for target in poses:
            if source == target:
                continue
            T_gt = np.linalg.inv(T_world[target]) @ T_world[source]
            angle = float(np.degrees(Rotation.from_matrix(T_gt[:3, :3]).magnitude()))
            if angle <= max_angle_deg:
                pairs.append(BunnyPair(source, target, T_gt, angle))
    return clouds, pairs, convention, size


def towards_scanner(cloud: PreparedCloud) -> PreparedCloud:
    """``cloud`` with its (PCA) normals turned towards +z, the scanner's side of each scan."""
    normals = cloud.normals.copy()
    normals[normals[:, 2] < 0] *= -1.0
    return dataclasses.replace(cloud, normals=normals)


@dataclass
class Row:
    """One method on one pair."""

    pair: str
    angle_deg: float
    error_r_deg: float
    error_t_m: float
    error_t_fraction: float
    fitness: float
    valid: bool
    time_s: float
    """From raw clouds: preparing both, then registering."""
    stages_s: dict[str, float] = dataclasses.field(default_factory=dict)


def errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(Error(R) deg, Error(t) m) with the package's metrics."""
    e = registration_errors(torch.tensor(T[None]), torch.tensor(T_gt[None]))
    return float(e.error_r_deg[0]), float(e.error_t[0])


def print_table(name: str, rows: list[Row]) -> dict[str, float]:
    """Print one method's per-pair table and its means/medians; returns them."""
    print(f'\n{name}')
    print(
        f'  {"pair":20s} {"GT deg":>7s} {"Err(R) deg":>10s} {"Err(t) mm":>10s} '
        f'{"Err(t) %":>9s} {"fitness":>7s} {"valid":>5s} {"time ms":>8s}'
    )
    for r in rows:
        print(
            f'  {r.pair:20s} {r.angle_deg:7.1f} {r.error_r_deg:10.3f} '
            f'{1e3 * r.error_t_m:10.2f} {100 * r.error_t_fraction:9.2f} {r.fitness:7.3f} '
            f'{"yes" if r.valid else "no":>5s} {1e3 * r.time_s:8.1f}'
        )
    summary: dict[str, float] = {}
    for label, reduce in (('mean', statistics.fmean), ('median', statistics.median)):
        values = {
            key: reduce([getattr(r, key) for r in rows])
            for key in ('error_r_deg', 'error_t_m', 'error_t_fraction', 'fitness', 'time_s')
        }
        summary |= {f'{key}_{label}': value for key, value in values.items()}
        print(
            f'  {label:20s} {"":7s} {values["error_r_deg"]:10.3f} '
            f'{1e3 * values["error_t_m"]:10.2f} {100 * values["error_t_fraction"]:9.2f} '
            f'{values["fitness"]:7.3f} {"":5s} {1e3 * values["time_s"]:8.1f}'
        )
    summary['valid_fraction'] = sum(r.valid for r in rows) / len(rows)
    summary['recall_5deg'] = sum(r.error_r_deg < 5.0 for r in rows) / len(rows)
    stages = {
        stage: statistics.fmean(r.stages_s[stage] for r in rows) for stage in rows[0].stages_s
    }
    summary |= {f'{stage}_s_mean': value for stage, value in stages.items()}
    print(
        f'  valid {sum(r.valid for r in rows)}/{len(rows)}, Error(R) < 5 deg: '
        f'{100 * summary["recall_5deg"]:.0f} %; mean ms per stage: '
        + ', '.join(f'{stage} {1e3 * value:.1f}' for stage, value in stages.items())
    )
    return summary


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description='ROPNet (network, network + refinement) and RANSAC-FPFH on the Stanford '
        'bunny scans.'
    )
    parser.add_argument(
        '--data',
        type=Path,
        default=DEFAULT_DATA,
        help=f'folder with bun.conf and the scans (default {DEFAULT_DATA})',
    )
    parser.add_argument(
        '--checkpoint',
        type=Path,
        default=None,
        help=f'checkpoint (default: the packaged {default_checkpoint_path()})',
    )
    parser.add_argument(
        '--max-angle',
        type=float,
        default=60.0,
        help='largest GT relative rotation of a pair (deg, default 60)',
    )
    parser.add_argument(
        '--normals',
        choices=('scanner', 'outward'),
        default='scanner',
        help='normal orientation (see the module docstring)',
    )
    parser.add_argument('--no-ransac', action='store_true', help='skip Open3D RANSAC-FPFH')
    parser.add_argument('--threads', type=int, default=1, help='torch/OpenMP threads')
    parser.add_argument('--json', type=Path, default=None, help='write the results here')
    parser.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='NAME=VALUE',
        help='a RegistrarConfig field of both runs, dotted (refine.max_iters=20; YAML value), '
        'repeatable',
    )
    return parser


def checkpoint_or_none(requested: Path | None) -> Path | None:
    """The checkpoint to load (``requested`` or the packaged one); None, with the error on
    stderr, where the file does not exist."""
    checkpoint = requested if requested is not None else default_checkpoint_path()
    if checkpoint.is_file():
        return checkpoint
    print(
        f'bench_bunny: error: checkpoint {checkpoint} does not exist'
        + (
            ' (no default checkpoint is packaged yet; pass --checkpoint PATH)'
            if requested is None
            else ''
        ),
        file=sys.stderr,
    )
    return None


def print_setup(
    args: argparse.Namespace,
    checkpoint: Path,
    convention: dict[str, float],
    num_scans: int,
    num_pairs: int,
    size: float,
) -> None:
    """The checkpoint, the check of bun.conf's convention and the scans, before the tables."""
    print(f'checkpoint: {checkpoint}')
    print(
        f'bun.conf convention: median NN distance bun045 -> bun000 in the world: '
        f'{1e3 * convention["R^T p + t"]:.3f} mm under R(q)^T p + t (used), '
        f'{1e3 * convention["R p + t"]:.3f} mm under R(q) p + t'
    )
    print(
        f'{num_scans} scans, {num_pairs} ordered pairs within {args.max_angle} deg; '
        f'bunny size (world bounding-box diagonal) {1e3 * size:.1f} mm; normals: '
        f'{args.normals}; {args.threads} thread(s)'
    )


def prepare_scans(
    registrar: Registrar, clouds: dict[str, np.ndarray], pairs: list[BunnyPair], normals: str
) -> tuple[dict[str, PreparedCloud], dict[str, float]]:
    """The scans of some pair prepared once (re-oriented for ``--normals scanner``), and the
    seconds each took."""
    prepared: dict[str, PreparedCloud] = {}
    prepare_s: dict[str, float] = {}
    for name, cloud in clouds.items():
        if any(name in (p.source, p.target) for p in pairs):
            start = time.perf_counter()
            prepared[name] = registrar.prepare(cloud)
            if normals == 'scanner':
                prepared[name] = towards_scanner(prepared[name])
            prepare_s[name] = time.perf_counter() - start
    return prepared, prepare_s


def open3d_ransac(skip: bool) -> tuple[type | None, str]:
    """Open3D's baselines class where it imports, and why not otherwise ('' when it does)."""
    if skip:
        return None, 'skipped (--no-ransac)'
    try:
        from bench_baselines import Open3DBaselines, load_open3d

        load_open3d()
        return Open3DBaselines, ''
    except ImportError as err:
        return None, f'skipped: {err}'


def registrar_row(
    registrar: Registrar,
    src: PreparedCloud,
    tgt: PreparedCloud,
    pair: BunnyPair,
    size: float,
    prep: float,
) -> Row:
    """One pair registered by one of the registrars; ``prep``: seconds to prepare both."""
    result = registrar.register(src, tgt)
    rot, trans = errors(result.T_target_source, pair.T_gt)
    return Row(
        f'{pair.source} -> {pair.target}',
        pair.angle_deg,
        rot,
        trans,
        trans / size,
        result.fitness,
        result.valid,
        prep + result.timings_s['total'],
        {
            'prepare': prep,
            'network': result.timings_s['network'],
            'refine': result.timings_s['refine'],
        },
    )


def ransac_row(
    ransac: type,
    base: RegistrarConfig,
    src: PreparedCloud,
    tgt: PreparedCloud,
    pair: BunnyPair,
    size: float,
    prep: float,
) -> Row:
    """One pair registered by Open3D's RANSAC on FPFH, judged as the registrar judges."""
    from bench_baselines import Open3DParams

    # Distances in voxels of the coarser cloud, as the registrar measures them.
    voxel = max(src.voxel_size_m, tgt.voxel_size_m)
    baselines = ransac(Open3DParams(fpfh_radius=5 * voxel, ransac_max_corr=1.5 * voxel, seed=0))
    start = time.perf_counter()
    T = baselines.ransac_fpfh(
        baselines.cloud(src.points, src.normals), baselines.cloud(tgt.points, tgt.normals)
    )
    elapsed = time.perf_counter() - start
    gate = base.refine.fitness_distance_voxels * voxel
    fitness, _ = alignment_quality(src.points, tgt.tree, T, gate)
    rot, trans = errors(T, pair.T_gt)
    return Row(
        f'{pair.source} -> {pair.target}',
        pair.angle_deg,
        rot,
        trans,
        trans / size,
        fitness,
        bool(fitness >= base.validation.min_fitness),
        prep + elapsed,
        {'prepare': prep, 'fpfh_ransac': elapsed},
    )


def register_pairs(
    pairs: list[BunnyPair],
    prepared: dict[str, PreparedCloud],
    prepare_s: dict[str, float],
    registrars: dict[str, Registrar],
    ransac: type | None,
    base: RegistrarConfig,
    size: float,
) -> dict[str, list[Row]]:
    """Every pair by every method; the rows per method."""
    rows: dict[str, list[Row]] = {name: [] for name in registrars}
    if ransac is not None:
        rows['RANSAC-FPFH (Open3D)'] = []
    for pair in pairs:
        src, tgt = prepared[pair.source], prepared[pair.target]
        prep = prepare_s[pair.source] + prepare_s[pair.target]
        for name, registrar in registrars.items():
            rows[name].append(registrar_row(registrar, src, tgt, pair, size, prep))
        if ransac is not None:
            rows['RANSAC-FPFH (Open3D)'].append(
                ransac_row(ransac, base, src, tgt, pair, size, prep)
            )
    return rows


def print_ransac_note(ransac_note: str) -> None:
    if ransac_note:
        print(f'\nRANSAC-FPFH (Open3D): {ransac_note}')
    else:
        print(
            '\nRANSAC-FPFH: on the dense clouds and normals the registrar prepared, FPFH '
            'radius 5 voxels, inlier distance 1.5 voxels; fitness over all dense source points, '
            'valid = fitness >= min_fitness'
        )


def write_json(
    args: argparse.Namespace,
    checkpoint: Path,
    size: float,
    convention: dict[str, float],
    ransac_note: str,
    rows: dict[str, list[Row]],
    summaries: dict[str, dict[str, float]],
) -> None:
    """The settings, each method's summary and its rows as JSON at ``--json``."""
    payload = {
        'checkpoint': str(checkpoint),
        'data': str(args.data),
        'normals': args.normals,
        'max_angle_deg': args.max_angle,
        'bunny_size_m': size,
        'convention_median_nn_m': convention,
        'threads': args.threads,
        'ransac': ransac_note or 'run',
        'methods': {
            name: {
                'summary': summaries[name],
                'pairs': [dataclasses.asdict(r) for r in method_rows],
            }
            for name, method_rows in rows.items()
        },
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(payload, indent=2, default=float) + '\n')
    print(f'wrote {args.json}')


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    overrides = parse_overrides(
        parser,
        '--set',
        args.set,
        {
            'network.checkpoint': 'see --checkpoint',
            'preparation.orient_normals': 'see --normals',
            'refine.enabled': 'both runs are made',
        },
    )
    os.environ['OMP_NUM_THREADS'] = str(args.threads)  # before open3d loads
    torch.set_num_threads(args.threads)
    checkpoint = checkpoint_or_none(args.checkpoint)
    if checkpoint is None:
        return 2
    try:
        base = config_from_dotted(
            {
                **overrides,
                'network.checkpoint': str(checkpoint),
                'preparation.orient_normals': 'outward',
            }
        )
        model = load_model(checkpoint)
        clouds, pairs, convention, size = load_bunny(args.data, args.max_angle)
    except RopnetError as err:
        print(f'bench_bunny: error: {err}', file=sys.stderr)
        return 2
    if not pairs:
        print(f'bench_bunny: error: no pair within {args.max_angle} deg', file=sys.stderr)
        return 2
    print_setup(args, checkpoint, convention, len(clouds), len(pairs), size)
    # The registrar's PCA normals; ``towards_scanner`` re-orients them for --normals scanner.
    registrars = {
        'network': Registrar(replace_dotted(base, {'refine.enabled': False}), model=model),
        'network + refinement': Registrar(base, model=model),
    }
    prepared, prepare_s = prepare_scans(registrars['network'], clouds, pairs, args.normals)
    ransac, ransac_note = open3d_ransac(args.no_ransac)
    rows = register_pairs(pairs, prepared, prepare_s, registrars, ransac, base, size)
    summaries = {name: print_table(name, method_rows) for name, method_rows in rows.items()}
    print_ransac_note(ransac_note)
    if args.json is not None:
        write_json(args, checkpoint, size, convention, ransac_note, rows, summaries)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
