"""Fit the calibrated quality of the Registrar (``Registration.quality``) on tuning pairs.

Every pair is registered with the Registrar (the defaults plus ``--set`` overrides, the quality
gate off so that ``valid`` reports the hard checks alone), and its quality signals
(``ropnet_core.registration.quality.QualitySignals``) and whether the result is within tolerance
(2 deg, and 2 % of the cloud's extent capped at 5 cm) are cached in ``--cache`` (an NPZ, one
entry per pair set and configuration), so a refit takes a second. The sets:

* ``--pairs FILE ...``: pairs files of ``ropnet-make-pairs`` (unit scale, random frames), the
  first ``--count`` pairs of each; the extent is the target's bounding-box diagonal;
* ``--rooms N``: ``N`` simulated rooms seen by a depth camera before and after a small motion;
* ``--sequences N``: consecutive frames of ``N`` turntable and ``N`` street scenarios
  (``ropnet_ros.scenarios``, seeds 101...) 0.1, 0.5 and 1 s apart, half of them with the
  motion of the interval before as the initial guess, as a tracker gives it;
* ``--report FILE ...`` and ``--bunny DIR``: registered and scored with the fitted model, never
  fitted on (held-out pairs, the Stanford bunny).

A logistic regression on the standardised signals and their squares is fitted on the tuning
sets; its threshold (the value for ``validation.min_quality``) is the smallest that gives a
precision (valid => within tolerance) of at least ``--precision`` on the tuning pairs' out-of-fold
qualities. It writes the model with its threshold (``--out``) and a reliability diagram
(``--plot``), and prints precision and recall per set::

    python benchmarks/fit_quality.py --pairs TUNE_CROP.npz TUNE_VIEW.npz --sequences 24 \\
        --rooms 24 --cache CACHE.npz [--report HELDOUT.npz ...] [--bunny DIR] \\
        [--set NAME=VALUE ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from overrides import parse_overrides
from scipy.spatial.transform import Rotation

from ropnet_core.checkpoint import load_model
from ropnet_core.data.pairs import load_pairs
from ropnet_core.errors import RopnetError
from ropnet_core.registration import Registrar, RegistrarConfig
from ropnet_core.registration.config import config_from_dotted
from ropnet_core.registration.quality import (
    FEATURES,
    QualityModel,
    default_quality_path,
    fit_logistic,
    translation_tolerance,
    within_tolerance,
)
from ropnet_core.registration.rigid import rotation_angle_deg
from ropnet_core.training.weights import weights_digest

REPO = Path(__file__).resolve().parents[1]
NEUTRAL = QualityModel(
    FEATURES,
    np.zeros(len(FEATURES)),
    np.ones(len(FEATURES)),
    np.zeros(len(FEATURES)),
    0.0,
    0.0,
    {},
)
"""Used while the signals are collected: the fitted model is not needed for them."""
Pair = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, float]
"""(source, target, T_gt, initial or None, extent (m)) of one registration problem."""


def _diagonal(points: np.ndarray) -> float:
    finite = points[np.isfinite(points).all(axis=1), :3]
    return float(np.linalg.norm(finite.max(axis=0) - finite.min(axis=0)))


def errors(T: np.ndarray, T_gt: np.ndarray, extent: float) -> tuple[float, float, float]:
    """(rotation error (deg), translation error (m), the translation tolerance (m))."""
    rotation = rotation_angle_deg(T, T_gt)
    return rotation, float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3])), translation_tolerance(extent)


def file_pairs(path: str, count: int) -> Iterator[Pair]:
    """The first ``count`` pairs of a pairs file, with their normals."""
    pairs = load_pairs(path)
    for i in range(min(count, len(pairs.src))):
        src, tgt = pairs.src[i], pairs.tgt[i]
        if pairs.src_normals is not None:
            src = np.concatenate([src, pairs.src_normals[i]], axis=1)
            tgt = np.concatenate([tgt, pairs.tgt_normals[i]], axis=1)
        yield src, tgt, np.asarray(pairs.T_gt[i], np.float64), None, _diagonal(tgt)


def sequence_pairs(count: int) -> Iterator[Pair]:
    """Consecutive frames of ``count`` turntable and street scenarios (seeds 101...)."""
    from ropnet_ros.scenes import scan, street_scenario, turntable_scenario

    for k in range(count):
        rng = np.random.default_rng(1000 + k)
        for scenario in (turntable_scenario(101 + k), street_scenario(101 + k)):
            start = float(rng.uniform(1.0, 7.0))
            for j, gap in enumerate((0.1, 0.5, 1.0)):
                T_before = scenario.pose_at(start - gap)
                T_target, T_source = scenario.pose_at(start), scenario.pose_at(start + gap)
                target = scan(scenario.scene, scenario.sensor, T_target, rng)
                source = scan(scenario.scene, scenario.sensor, T_source, rng)
                T_gt = np.linalg.inv(T_target) @ T_source
                initial = np.linalg.inv(T_before) @ T_target if (j + k) % 2 else None
                yield source, target, T_gt, initial, _diagonal(target)


def _room(rng: np.random.Generator):
    """A closed room (floor, ceiling, four walls) of 3-7 m with three to six boxes."""
    from ropnet_ros.scenes import Box, Plane, Scene

    size = rng.uniform((3.0, 3.0, 2.4), (7.0, 6.0, 3.0))
    planes = [
        Plane(tuple(float(v) for v in size * side), tuple(float(n) for n in normal))
        for side, normal in (
            ((0, 0, 0), (0, 0, 1)),
            ((0, 0, 1), (0, 0, -1)),
            ((0, 0, 0), (1, 0, 0)),
            ((1, 0, 0), (-1, 0, 0)),
            ((0, 0, 0), (0, 1, 0)),
            ((0, 1, 0), (0, -1, 0)),
        )
    ]
    boxes = []
    for _ in range(int(rng.integers(3, 7))):
        half = rng.uniform(0.15, 0.6, size=3)
        centre = rng.uniform(half, size - half)
        centre[2] = half[2]
        boxes.append(Box(tuple(float(c) for c in centre), tuple(float(h) for h in half)))
    return Scene([*planes, *boxes]), size


def room_pairs(count: int) -> Iterator[Pair]:
    """``count`` rooms seen by a depth camera (8 m range) before and after a motion of
    5 cm / 3 deg, 15 cm / 8 deg and 30 cm / 15 deg (seeds 201...)."""
    from ropnet_ros.scenes import DepthCamera, look_at, scan

    camera = DepthCamera(max_range_m=8.0)
    for k in range(count):
        rng = np.random.default_rng(201 + k)
        scene, size = _room(rng)
        eye = size * rng.uniform((0.3, 0.3, 0.45), (0.7, 0.7, 0.6))
        T_target = look_at(eye, size * rng.uniform((0.0, 0.0, 0.2), (1.0, 1.0, 0.5)))
        target = scan(scene, camera, T_target, rng)
        for step_m, turn_deg in ((0.05, 3.0), (0.15, 8.0), (0.3, 15.0)):
            axis = rng.normal(size=3)
            move = np.eye(4)
            move[:3, :3] = Rotation.from_rotvec(
                np.radians(turn_deg) * axis / np.linalg.norm(axis)
            ).as_matrix()
            move[:3, 3] = step_m * rng.normal(size=3) / np.sqrt(3.0)
            T_source = T_target @ move
            source = scan(scene, camera, T_source, rng)
            yield source, target, move, None, _diagonal(target)


def bunny_pairs(root: str, max_angle_deg: float) -> Iterator[Pair]:
    """The ordered Stanford bunny scan pairs of ``bench_bunny`` within ``max_angle_deg``."""
    from bench_bunny import load_bunny

    clouds, pairs, _, size = load_bunny(Path(root), max_angle_deg)
    for pair in pairs:
        yield clouds[pair.source], clouds[pair.target], pair.T_gt, None, size


def collect(registrar: Registrar, pairs: Iterator[Pair], name: str, prepare=None) -> dict:
    """Register every pair; returns the signals ``X`` (M, F), within tolerance ``y`` (M,),
    the errors ``errors`` (M, 3) (:func:`errors`), the hard checks' verdict ``hard`` (M,) and
    the seconds per pair ``seconds`` (M,)."""
    rows: dict[str, list] = {'X': [], 'y': [], 'hard': [], 'seconds': [], 'errors': []}
    tick = time.perf_counter()
    for i, (source, target, T_gt, initial, extent) in enumerate(pairs):
        start = time.perf_counter()
        try:
            if prepare is not None:
                source, target = prepare(source), prepare(target)
            registration = registrar.register(source, target, initial)
        except RopnetError as err:
            print(f'  {name} pair {i}: skipped ({err})', flush=True)
            continue
        rows['X'].append(registration.quality_signals.vector())
        rows['y'].append(within_tolerance(registration.T_target_source, T_gt, extent))
        rows['hard'].append(registration.valid)
        rows['errors'].append(errors(registration.T_target_source, T_gt, extent))
        rows['seconds'].append(time.perf_counter() - start)
        if (i + 1) % 16 == 0:
            print(
                f'  {name}: {i + 1} pairs, {np.mean(rows["y"]):.0%} within tolerance, '
                f'{time.perf_counter() - tick:.0f} s',
                flush=True,
            )
    return {
        'X': np.array(rows['X']).reshape(-1, len(FEATURES)),
        'y': np.array(rows['y'], dtype=bool),
        'hard': np.array(rows['hard'], dtype=bool),
        'seconds': np.array(rows['seconds']),
        'errors': np.array(rows['errors']).reshape(-1, 3),
    }


def cached(cache: dict, key: str, make) -> dict:
    """``cache[key]`` (a dict of arrays), made by ``make()`` when missing."""
    if key not in cache:
        cache[key] = make()
    return cache[key]


def load_cache(path: Path | None) -> dict:
    if path is None or not path.is_file():
        return {}
    with np.load(path, allow_pickle=False) as data:
        cache: dict = {}
        for name in data.files:
            key, _, field = name.rpartition('::')
            cache.setdefault(key, {})[field] = data[name]
    return cache


def save_cache(path: Path | None, cache: dict) -> None:
    if path is not None:
        flat = {f'{key}::{f}': v for key, arrays in cache.items() for f, v in arrays.items()}
        np.savez(path, **flat)


def precision_recall(valid: np.ndarray, y: np.ndarray) -> tuple[float, float, int]:
    """(precision, recall, number valid) of ``valid`` (M,) against within tolerance ``y``."""
    count = int(valid.sum())
    precision = float((valid & y).sum() / count) if count else float('nan')
    recall = float((valid & y).sum() / y.sum()) if y.sum() else float('nan')
    return precision, recall, count


def choose_threshold(q: np.ndarray, hard: np.ndarray, y: np.ndarray, precision: float) -> float:
    """The smallest threshold on the qualities ``q`` (M,) whose valid results (``hard`` and
    ``q >= threshold``) have at least ``precision``; 1 when none has."""
    for t in np.unique(np.ceil(q[hard] * 1000.0) / 1000.0):
        p, _, count = precision_recall(hard & (q >= t), y)
        if count and p >= precision:
            return float(t)
    return 1.0


def design(z: np.ndarray) -> np.ndarray:
    """(M, 2 F) the standardised signals ``z`` (M, F) and their squares."""
    return np.concatenate([z, z**2], axis=1)


def fit(
    X: np.ndarray, y: np.ndarray, l2: float, features: tuple[str, ...] = FEATURES
) -> QualityModel:
    """The logistic model of ``y`` (M,) on the ``features`` of the signals ``X`` (M, F) and
    their squares (threshold 0). Products of two signals fit the tuning pairs no better out of
    fold and extrapolate worse: a clean room scan, unlike any tuning pair, scored 0.6 with
    them."""
    X = X[:, [FEATURES.index(name) for name in features]]
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale < 1e-9] = 1.0
    F = X.shape[1]
    w, intercept = fit_logistic(design((X - mean) / scale), y, l2)
    return QualityModel(features, mean, scale, w[:F], intercept, 0.0, {}, np.diag(w[F:]))


def out_of_fold(
    X: np.ndarray, y: np.ndarray, l2: float, features: tuple[str, ...] = FEATURES, folds: int = 5
) -> np.ndarray:
    """(M,) every pair's quality from the model fitted on the other folds (fixed by seed)."""
    fold = np.random.default_rng(0).permutation(len(y)) % folds
    q = np.zeros(len(y))
    for k in range(folds):
        model = fit(X[fold != k], y[fold != k], l2, features)
        q[fold == k] = model.probabilities(X[fold == k])
    return q


def cross_validated_l2(
    X: np.ndarray, y: np.ndarray, features: tuple[str, ...], choices=(1.0, 3.0, 10.0, 30.0)
) -> float:
    """The penalty of the lowest 5-fold log-loss on the tuning pairs."""
    losses = []
    for l2 in choices:
        p = np.clip(out_of_fold(X, y, l2, features), 1e-6, 1 - 1e-6)
        losses.append(-float(np.mean(np.where(y, np.log(p), np.log(1 - p)))))
        print(f'  l2 {l2:g}: cross-validated log-loss {losses[-1]:.4f}')
    return float(choices[int(np.argmin(losses))])


def reliability_plot(path: Path, sets: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Observed share within tolerance against the predicted quality, ten bins per set."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot([0, 1], [0, 1], color='0.6', lw=1, ls='--', label='perfect calibration')
    edges = np.linspace(0, 1, 11)
    for name, (q, y) in sets.items():
        bins = np.clip(np.digitize(q, edges) - 1, 0, 9)
        xs, ys, ns = [], [], []
        for b in range(10):
            if (bins == b).any():
                xs.append(q[bins == b].mean())
                ys.append(y[bins == b].mean())
                ns.append(int((bins == b).sum()))
        line = ax.plot(xs, ys, marker='o', label=f'{name} ({len(q)} pairs)')[0]
        for x, y_bin, n in zip(xs, ys, ns):
            ax.annotate(
                str(n),
                (x, y_bin),
                fontsize=7,
                color=line.get_color(),
                xytext=(3, -9),
                textcoords='offset points',
            )
    ax.set_xlabel('predicted quality (bin mean; numbers: pairs per bin)')
    ax.set_ylabel('observed share within tolerance')
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(loc='upper left', fontsize=8)
    ax.set_title('Registration.quality: reliability')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(name: str, data: dict, model: QualityModel) -> tuple[np.ndarray, np.ndarray]:
    """Print precision and recall of ``valid`` on one set (with and without the quality)."""
    q = model.probabilities(data['X'])
    y, hard = data['y'], data['hard']
    p_old, r_old, n_old = precision_recall(hard, y)
    p, r, n = precision_recall(hard & (q >= model.threshold), y)
    print(
        f'{name:28s} {len(y):4d} pairs, {y.mean():6.1%} within tolerance | hard checks only: '
        f'precision {p_old:6.1%} recall {r_old:6.1%} ({n_old} valid) | with quality >= '
        f'{model.threshold:.3f}: precision {p:6.1%} recall {r:6.1%} ({n} valid)'
    )
    return q, y


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--pairs', nargs='*', default=[], help='tuning pairs files')
    parser.add_argument('--count', type=int, default=256, help='pairs used per pairs file')
    parser.add_argument('--sequences', type=int, default=24, help='tuning scenarios per kind')
    parser.add_argument('--rooms', type=int, default=24, help='tuning rooms (3 pairs each)')
    parser.add_argument('--report', nargs='*', default=[], help='held-out pairs (report only)')
    parser.add_argument('--bunny', help='Stanford bunny directory (report only)')
    parser.add_argument('--max-angle', type=float, default=60.0, help='bunny pairs (deg)')
    parser.add_argument('--cache', type=Path, help='NPZ of the signals (read and extended)')
    parser.add_argument('--out', type=Path, default=default_quality_path())
    parser.add_argument('--plot', type=Path, default=REPO / 'docs' / 'quality_reliability.png')
    parser.add_argument('--precision', type=float, default=0.99, help='target precision')
    parser.add_argument('--checkpoint', help='network checkpoint (default: the packaged one)')
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--set', action='append', default=[], metavar='NAME=VALUE')
    parser.add_argument(
        '--features',
        nargs='+',
        choices=FEATURES,
        default=list(FEATURES),
        metavar='SIGNAL',
        help='the signals the model reads (default: all of them; fewer for an ablation)',
    )
    return parser


def configuration_tag(config: RegistrarConfig, registrar: Registrar) -> str:
    """8 hex digits naming the whole configuration and the network's weights, so that cached
    signals are registered again after a change of either (a new default included)."""
    digest = hashlib.sha1(
        json.dumps(dataclasses.asdict(config), sort_keys=True, default=str).encode()
    )
    digest.update(weights_digest(registrar.model).encode())
    digest.update(','.join(FEATURES).encode())  # the signals a cached row holds
    return digest.hexdigest()[:8]


def gather(args: argparse.Namespace, overrides: dict, cache: dict) -> tuple[dict, dict]:
    """The tuning and report sets' signals (``name -> collect()``), from the cache or made."""
    model = load_model(args.checkpoint) if args.checkpoint else None
    config = config_from_dotted({**overrides, 'validation.min_quality': 0.0})
    registrar = Registrar(config, model=model or None, quality=NEUTRAL)
    tag = configuration_tag(config, registrar)
    tune, held = {}, {}
    for path in args.pairs:
        name = f'{Path(path).stem}@{args.count}@{tag}'
        tune[name] = cached(
            cache, name, lambda p=path, n=name: collect(registrar, file_pairs(p, args.count), n)
        )
        save_cache(args.cache, cache)
    if args.sequences:
        name = f'sequences@{args.sequences}@{tag}'
        tune[name] = cached(
            cache, name, lambda: collect(registrar, sequence_pairs(args.sequences), name)
        )
        save_cache(args.cache, cache)
    if args.rooms:
        name = f'rooms@{args.rooms}@{tag}'
        tune[name] = cached(cache, name, lambda: collect(registrar, room_pairs(args.rooms), name))
        save_cache(args.cache, cache)
    for path in args.report:
        name = f'{Path(path).stem}@{args.count}@{tag}'
        held[name] = cached(
            cache, name, lambda p=path, n=name: collect(registrar, file_pairs(p, args.count), n)
        )
        save_cache(args.cache, cache)
    if args.bunny:
        held.update(gather_bunny(args, overrides, cache, model, tag))
    return tune, held


def gather_bunny(args, overrides: dict, cache: dict, model, tag: str) -> dict:
    """The bunny's signals, registered as ``bench_bunny`` does (outward PCA normals turned
    towards the scanner)."""
    from bench_bunny import towards_scanner

    config = config_from_dotted(
        {**overrides, 'validation.min_quality': 0.0, 'preparation.orient_normals': 'outward'}
    )
    registrar = Registrar(config, model=model, quality=NEUTRAL)
    name = f'bunny@{args.max_angle:g}@{tag}'
    data = cached(
        cache,
        name,
        lambda: collect(
            registrar,
            bunny_pairs(args.bunny, args.max_angle),
            name,
            prepare=lambda cloud: towards_scanner(registrar.prepare(cloud)),
        ),
    )
    save_cache(args.cache, cache)
    return {name: data}


def fitted(
    tune: dict, precision: float, info: dict, features: tuple[str, ...] = FEATURES
) -> tuple[QualityModel, np.ndarray]:
    """The model fitted on every tuning set, with its threshold and a record of the fit.

    The threshold is chosen on out-of-fold qualities (each pair scored by the model fitted
    on the other folds), not on the fitted model's own, which would flatter it. Returns the
    model and those (M,) out-of-fold qualities."""
    X = np.concatenate([d['X'] for d in tune.values()])
    y = np.concatenate([d['y'] for d in tune.values()])
    hard = np.concatenate([d['hard'] for d in tune.values()])
    print(f'fitting on {len(y)} tuning pairs, {y.mean():.1%} within tolerance')
    l2 = cross_validated_l2(X, y, features)
    q_oof = out_of_fold(X, y, l2, features)
    threshold = choose_threshold(q_oof, hard, y, precision)
    p, r, n = precision_recall(hard & (q_oof >= threshold), y)
    print(
        f'l2 {l2:g}; threshold {threshold:.3f} (out of fold): precision {p:.1%}, '
        f'recall {r:.1%} ({n} valid)'
    )
    for target in (0.98, 0.97, 0.95, 0.9):
        t = choose_threshold(q_oof, hard, y, target)
        tp, tr, _ = precision_recall(hard & (q_oof >= t), y)
        print(
            f'  for precision >= {target:.0%}: threshold {t:.3f}, out of fold {tp:.1%} / {tr:.1%}'
        )
    model = fit(X, y, l2, features)
    for name, c in sorted(zip(features, model.coef), key=lambda nc: -abs(nc[1])):
        print(f'  {name:18s} {c:+.3f}')
    record = {
        **info,
        'l2': l2,
        'tuning_sets': {name: len(d['y']) for name, d in tune.items()},
        'out_of_fold_precision': p,
        'out_of_fold_recall': r,
    }
    return dataclasses.replace(model, threshold=threshold, info=record), q_oof


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    overrides = parse_overrides(
        parser, '--set', args.set, {'validation.min_quality': 'the fit chooses it'}
    )
    torch.set_num_threads(args.threads)
    try:
        RegistrarConfig()  # the defaults must build
        cache = load_cache(args.cache)
        tune, held = gather(args, overrides, cache)
    except RopnetError as err:
        print(f'fit_quality: error: {err}', file=sys.stderr)
        return 2
    if not tune:
        parser.error('no tuning set: give --pairs and/or --sequences')
    info = {
        'overrides': overrides,
        'tolerance': '2 deg and min(2 % of the extent, 0.05 m)',
        'precision_target': args.precision,
    }
    model, q_oof = fitted(tune, args.precision, info, tuple(args.features))
    args.out.write_text(json.dumps(model.to_dict(), indent=1) + '\n')
    print(f'wrote {args.out}')
    y_tune = np.concatenate([d['y'] for d in tune.values()])
    curves = {'tuning pairs, out of fold': (q_oof, y_tune)}
    for group, sets in (('tuning', tune), ('report only', held)):
        print(f'-- {group}')
        scored = [report(name, data, model) for name, data in sets.items()]
        if group == 'report only' and scored:
            curves['held-out pairs and bunny'] = tuple(np.concatenate(a) for a in zip(*scored))
    reliability_plot(args.plot, curves)
    print(f'wrote {args.plot}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
