"""Configuration of the :class:`~ropnet_core.registration.Registrar`: one frozen section per stage.

Lengths are in metres unless the name says voxels (of the coarser of the two dense clouds, so one
configuration serves a tabletop depth camera and a street LiDAR). Build it from a nested YAML
mapping with ``config_from_dict(RegistrarConfig, data)``, e.g. ``{'refine': {'max_iters': 20}}``.
Every section checks its own fields and raises :class:`InputError` naming the field.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

import torch

from ropnet_core.config import config_from_dict, config_to_dict
from ropnet_core.errors import InputError
from ropnet_core.preprocess import ORIENTATIONS, SAMPLINGS
from ropnet_core.registration.checks import boolean, choice, integer, number, numbers

__all__ = [
    'FEATURE_MATCHES',
    'OBJECTIVES',
    'FeaturesConfig',
    'NetworkConfig',
    'NetworkTurnsConfig',
    'PreparationConfig',
    'RefineConfig',
    'RegistrarConfig',
    'StartsConfig',
    'ValidationConfig',
    'config_from_dotted',
    'field_paths',
    'nest_dotted',
    'replace_dotted',
]

FEATURE_MATCHES = ('union', 'mutual')
"""Descriptor matching modes of ``FeaturesConfig.matches``."""

OBJECTIVES = ('symmetric', 'plane')
"""ICP objectives of ``RefineConfig.objective``."""


@dataclass(frozen=True)
class NetworkConfig:
    """The network: checkpoint, device, precision, compilation, iterations."""

    checkpoint: str | None = None
    """Checkpoint file; None = the packaged default."""
    device: str = 'cpu'
    """Torch device of the network ('cpu', 'cuda', 'cuda:1', ...)."""
    bf16: bool | None = None
    """Run the network under bf16 autocast. None = where the hardware has native bf16 matmuls
    (:func:`~ropnet_core.registration.network.native_bf16`), where it is faster at no cost in
    accuracy (network 9.77 vs 9.75 deg on held-out pairs, the same after ICP;
    ``benchmarks/bench_registrar.py``); elsewhere emulated bf16 is slower than fp32."""
    compile: bool = False
    """Compile the CG module and transformer with ``torch.compile`` (in place). On a 2-core CPU
    it took 18-20 % off the network (``benchmarks/bench_registrar.py --compile``), but the
    first registration compiles (2-20 s) and a CPU needs a C++ compiler (without one the
    network stays eager, see ``Registrar.compiled``). Off so that a node starts at once."""
    num_iters: int | None = 2
    """TFMR iterations; None = the checkpoint's test-time value (3 for the packaged one). Two:
    after the refinement they are as accurate as three on tuning pairs (random frames, 64 crop
    pairs 5.16° / 0.74° mean / median against 4.11° / 0.73°, 64 view pairs 5.08° / 0.44°
    against 6.39° / 0.48°; one pair each way decides the means) and 23-29 % faster."""

    def __post_init__(self) -> None:
        if self.checkpoint is not None and not isinstance(self.checkpoint, str):
            raise InputError(
                f'NetworkConfig.checkpoint must be a path or None, got {self.checkpoint!r}'
            )
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as err:
            raise InputError(
                f'NetworkConfig.device {self.device!r} is not a torch device'
            ) from err
        if self.bf16 is not None and not isinstance(self.bf16, bool):
            raise InputError('NetworkConfig.bf16 must be a bool or None (auto)')
        boolean(self, 'compile')
        integer(self, 'num_iters', 1)


@dataclass(frozen=True)
class PreparationConfig:
    """Cleaning, voxel grid, normals and the network sample (:mod:`ropnet_core.preprocess`)."""

    num_points: int = 717
    """Points per cloud given to the network (717 = 70 % of 1024, as in training)."""
    sampling: str = 'random'
    """'random' (like the training pairs, uniform over the voxel grid) or 'fps'."""
    voxel_size_m: float | None = None
    """Voxel edge of the dense cloud (m); None or 0 = ``voxel_auto_fraction`` of the extent."""
    voxel_auto_fraction: float = 1 / 64
    """Automatic voxel edge as a fraction of the cloud's robust bounding-box diagonal."""
    max_dense_points: int = 6000
    """The voxel grows until the dense cloud has at most this many points (bounds the time)."""
    min_range_m: float = 0.0
    """Drop points closer to the sensor (the cloud's origin); 0 = off."""
    max_range_m: float = 0.0
    """Drop points farther from the sensor; 0 = off."""
    normal_neighbors: int = 10
    """k of the PCA normals, when the input has none."""
    orient_normals: str = 'sensor'
    """'sensor': normals face the cloud's origin (scans); 'outward': away from the centroid."""
    min_points: int = 32
    """Fewest points a cloud must keep after cleaning and downsampling."""

    def __post_init__(self) -> None:
        choice(self, 'sampling', SAMPLINGS)
        choice(self, 'orient_normals', ORIENTATIONS)
        for name, low in (('num_points', 8), ('max_dense_points', 8), ('normal_neighbors', 3)):
            integer(self, name, low)
        integer(self, 'min_points', 8)
        number(self, 'voxel_size_m', 0.0)
        number(self, 'voxel_auto_fraction', 1e-6)
        number(self, 'min_range_m', 0.0)
        number(self, 'max_range_m', 0.0)
        if self.max_range_m and self.max_range_m <= self.min_range_m:
            raise InputError(
                f'PreparationConfig.max_range_m ({self.max_range_m}) must exceed '
                f'min_range_m ({self.min_range_m})'
            )


@dataclass(frozen=True)
class RefineConfig:
    """Point-to-plane ICP on the dense clouds, its acceptance rule and the shared scores."""

    enabled: bool = True
    """Refine the start (the network's estimate or the caller's) with ICP."""
    max_iters: int = 10
    """Most Gauss-Newton steps."""
    max_corr_voxels: float = 6.0
    """Correspondence gate of the first (coarse) stage, in voxels; the Huber threshold is a
    third of the gate."""
    final_corr_voxels: float = 2.0
    """Gate of the second (fine) stage, in voxels. 6 then 2 beat a single gate of 3 or 6 on
    every scene of ``benchmarks/bench_registrar.py``."""
    objective: str = 'symmetric'
    """'symmetric' (residuals along the mean of both normals, less bias on curved surfaces) or
    'plane' (classic point-to-plane, target normals only)."""
    fitness_tolerance: float = 0.01
    """ICP's result is kept when it explains at least the share of the source its start did,
    or nearly that share (less this) at a lower inlier RMSE; otherwise the start is kept. The
    inlier gate (``fitness_distance_voxels``) is too wide to see a start a few centimetres off
    on a coarse voxel, so ICP's correct result can lose a fraction of a percent to it; 0 keeps
    only results that explain no less."""
    step_damping: float = 0.0
    """Levenberg-Marquardt damping of every ICP step, a fraction of the largest eigenvalue of
    its 6x6 system (``refine.point_to_plane_icp``): a weakly constrained direction stays near
    the start. 0 (Gauss-Newton): 0.02 helped tuning pairs but not held-out ones (model card)."""
    max_points: int = 2000
    """Source points used by ICP and the fitness (a fixed random subset of the dense cloud)."""
    fitness_distance_voxels: float = 1.0
    """A moved source point within this many voxels of the target is an inlier."""
    drift_penalty: float = 0.002
    """Where the first ICP, the tight-gate ICP, the near starts, the feature candidate and the
    network turns are compared, each one's share of the pair explained is lowered by this much
    per degree its refined pose lies from its start (0 = off; 30 deg costs 0.06): the network's
    estimate is a prior. Far turns use ``StartsConfig.turn_margin`` instead. With the tight
    gate it took 512 tuning pairs from 2.47 to 2.04 deg mean Error(R) (MODEL_CARD.md)."""
    fallback_below_fitness: float = 0.7
    """The candidate stages after the first ICP run only when its fitness is below this
    (1 = always): consecutive frames that fit do not pay for them. Sparse object scans fit
    below it even when aligned (0.4-0.6 on held-out procedural pairs)."""
    fallback_below_quality: float = 0.95
    """They also run only when the calibrated quality of the first refinement (the
    :attr:`Registration.quality` it would have without them) is below this (1 = the fitness
    alone decides): a sparse pair that fits below ``fallback_below_fitness`` but is plainly
    right does not pay for them. Chosen on 128 + 128 tuning pairs in random frames (the model
    card's stage table): at 0.95 no pair's share within 2 deg changed and the mean time per
    crop / view pair fell by 37 % / 10 %; 0.9 and 0.8 lost a pair within 2 deg on each set."""
    all_starts: bool = True
    """ICP also runs from the starts the fit did not choose: the identity and, when both are
    given, the other of the network's estimate and the caller's ``initial`` (a motion prior).
    One that then explains more of the pair (the source on the target and the target on the
    source) replaces the first refinement, so the network's estimate can never leave a result
    worse than no network at all. False: ICP from the better-fitting start only."""

    def __post_init__(self) -> None:
        boolean(self, 'enabled')
        boolean(self, 'all_starts')
        choice(self, 'objective', OBJECTIVES)
        integer(self, 'max_iters', 0)
        integer(self, 'max_points', 8)
        number(self, 'max_corr_voxels', 1e-6)
        number(self, 'final_corr_voxels', 1e-6)
        number(self, 'fitness_tolerance', 0.0, high=1)
        number(self, 'step_damping', 0.0)
        number(self, 'fitness_distance_voxels', 1e-6)
        number(self, 'drift_penalty', 0.0)
        number(self, 'fallback_below_fitness', 0.0)
        number(self, 'fallback_below_quality', 0.0, high=1)


@dataclass(frozen=True)
class StartsConfig:
    """Multi-start ICP around the first estimate: a tight gate, near starts, far turns."""

    count: int = 8
    """Near starts: the first estimate turned by ``angle_deg`` about the moved source centroid
    (8 cube diagonals, then 6 face axes, then a spiral); they step together on ``points``
    source points. 0 = none. Settled on pairs of the training families
    (``benchmarks/bench_refine_pairs.py``, MODEL_CARD.md)."""
    angle_deg: float = 25.0
    """How far each near start is turned (deg)."""
    points: int = 200
    """Source points of the multi-start stage; also the fixed target points of the reverse
    fitness (the target's share explained by the source) that every pair score uses."""
    iters: int = 6
    """Gauss-Newton steps of every start (at the coarse gate)."""
    candidates: int = 3
    """How many of the best-fitting near starts (distinct end poses within ``reach_deg``) are
    refined to convergence. After a few steps a wrong pose can still fit better; converged,
    the right basin fitted better in nine of ten failures on pairs of the training families."""
    reach_deg: float = 30.0
    """A near start that ends farther than this from the first estimate (deg) is discarded:
    on a nearly symmetric shape ICP can slide far to a wrong pose that fits more points."""
    margin: float = 0.05
    """A near start replaces the first estimate only when its score (the mean of the source's
    fitness on the target and the target's on the source, less drift) is higher by more than
    this, so a pair the first estimate solves is refined as without restarts."""
    tight_corr_voxels: float = 3.0
    """ICP from the first estimate again with this coarse gate (0 = off); it refines the same
    start, so it wins whenever it scores higher (no margin). On a sparse partial pair the wide
    gate can match the parts that do not overlap and drag a pose the network had within 5 deg
    30 deg off (MODEL_CARD.md). Skipped when equal to ``RefineConfig.max_corr_voxels``."""
    turn_angles_deg: tuple[float, ...] = (30.0, -30.0, 60.0, -60.0)
    """Far starts: the first estimate turned by each angle (deg) about each principal axis of
    the target, through the moved source centroid (12 starts), stepping with the near ones. A
    nearly symmetric shape (a gear, a bent pipe) fits a wrong pose 30-70 deg off almost as well
    as the right one."""
    turn_candidates: int = 2
    """How many of the best-fitting far starts (distinct end poses, more than 5 deg from the
    first estimate, the near candidates and each other) are refined; 0 = no far starts. None
    on degenerate geometry (``ValidationConfig.min_condition_ratio``)."""
    turn_margin: float = 0.1
    """A far candidate wins only when it explains more of the pair by more than this; one that
    explains less than the current estimate minus this after the multi-start stage is not
    refined. Wrong far poses won by 0.05-0.07, right ones gained 0.11-0.27 (MODEL_CARD.md)."""

    def __post_init__(self) -> None:
        integer(self, 'count', 0)
        integer(self, 'points', 8)
        integer(self, 'iters', 1)
        integer(self, 'candidates', 1)
        integer(self, 'turn_candidates', 0)
        for name in ('angle_deg', 'reach_deg', 'margin', 'tight_corr_voxels', 'turn_margin'):
            number(self, name, 0.0)
        numbers(self, 'turn_angles_deg', positive=False)


@dataclass(frozen=True)
class FeaturesConfig:
    """A candidate from matched FPFH descriptors and Fast Global Registration."""

    enabled: bool = True
    """FPFH features of both dense clouds, nearest descriptors both ways filtered by FGR's tuple
    test, and FGR (:mod:`ropnet_core.global_registration`); refined, it wins by
    ``StartsConfig.margin`` (ending within ``StartsConfig.reach_deg`` of the first estimate) or
    ``StartsConfig.turn_margin`` (farther, up to ``reach_deg``). It reaches the right basin
    where the network is 10-40 deg off."""
    radii_voxels: tuple[float, ...] = (6.0,)
    """FPFH neighbourhood radii, in voxels: one set of descriptors per radius."""
    matches: tuple[str, ...] = ('union',)
    """Matching modes per radius, each giving one FGR estimate: 'union' (every point's nearest
    descriptor, both ways) and / or 'mutual' (pairs that are each other's nearest). Radii (6, 9)
    with both modes and two candidates gave 2.33 against 2.40 deg mean on 1,024 pairs (paired
    95 % interval -0.22 to +0.13) for a third more time (MODEL_CARD.md)."""
    candidates: int = 1
    """How many FGR estimates (those that explain most of the pair as they are, distinct by
    more than 1 deg) are refined and compared with the estimate."""
    max_neighbors: int = 100
    """Most neighbours of an FPFH neighbourhood."""
    max_points: int = 2000
    """Descriptors use a fixed random subset of at most this many dense points per cloud."""
    corr_voxels: float = 1.0
    """FGR's final robust-kernel scale, in voxels."""
    reach_deg: float = 75.0
    """The candidate is discarded when it ends farther than this from the first estimate (deg):
    a flipped pose of a symmetric shape (about 180 deg away) can fit better than the right one."""

    def __post_init__(self) -> None:
        boolean(self, 'enabled')
        numbers(self, 'radii_voxels', positive=True)
        if not isinstance(self.matches, tuple) or not all(
            m in FEATURE_MATCHES for m in self.matches
        ):
            raise InputError(
                f'FeaturesConfig.matches must be a tuple of {FEATURE_MATCHES}, '
                f'got {self.matches!r}'
            )
        integer(self, 'candidates', 1)
        integer(self, 'max_neighbors', 1)
        integer(self, 'max_points', 8)
        number(self, 'corr_voxels', 1e-6)
        number(self, 'reach_deg', 0.0)


@dataclass(frozen=True)
class NetworkTurnsConfig:
    """The network on turned copies of the source."""

    count: int = 6
    """Copies of the source turned by ``angle_deg`` about its centroid (the axes of
    ``refine.perturbed_starts``), one network batch; 0 = off. The network's error
    depends on how the source is posed: 20-30 deg off, a turned copy often lands in the right
    basin. Run after the feature candidate: run first, a copy could win on a pair the feature
    candidate solves better (five of 384 pairs of the training families, MODEL_CARD.md)."""
    angle_deg: float = 30.0
    """How far each copy is turned (deg)."""
    candidates: int = 2
    """How many of the copies' estimates (those that explain most of the pair as they are,
    distinct by more than 2 deg from each other and the first estimate) are refined."""
    margin: float = 0.02
    """A copy's refined estimate wins when its score beats the current one by more than this,
    its drift counted from its own network estimate."""

    def __post_init__(self) -> None:
        integer(self, 'count', 0)
        integer(self, 'candidates', 1)
        for name in ('angle_deg', 'margin'):
            number(self, name, 0.0)


@dataclass(frozen=True)
class ValidationConfig:
    """When a registration is valid."""

    min_fitness: float = 0.3
    """A registration with a smaller inlier fraction is invalid."""
    min_condition_ratio: float = 0.02
    """A registration whose point-to-plane information matrix has a smallest / largest
    eigenvalue ratio below this is invalid (degenerate geometry); 0 = off. The ill-posed scenes
    of ``test/test_hardening_node.py`` give <= 0.013 (corridor), well-posed rooms >= 0.08 and the
    simulated street's frames 0.027-0.06 (docs/hardening.md)."""
    min_quality: float = 0.0
    """A registration whose :attr:`Registration.quality` (the calibrated probability that it is
    within tolerance, docs/quality.md) is below this is invalid; 0 = off. The packaged model
    carries its threshold for a precision of 99 % out of fold on its tuning pairs
    (``Registrar.quality.threshold``, ``benchmarks/fit_quality.py``). Off by default: at that
    threshold many correct frames of a sequence, and registrations made from an ``initial``
    guess or with an untrained network, are rejected too (docs/quality.md)."""
    quality_model: str | None = None
    """Quality model file (JSON of ``benchmarks/fit_quality.py``); None = the packaged one."""

    def __post_init__(self) -> None:
        number(self, 'min_fitness', 0.0, high=1)
        number(self, 'min_condition_ratio', 0.0, high=1)
        number(self, 'min_quality', 0.0, high=1)
        if self.quality_model is not None and not isinstance(self.quality_model, str):
            raise InputError(
                'ValidationConfig.quality_model must be a path or None, '
                f'got {self.quality_model!r}'
            )


@dataclass(frozen=True)
class OverlapConfig:
    """How :attr:`Registration.overlap_score` is made (:mod:`.overlap`)."""

    aligned_weight: float = 0.8
    """Share of the alignment's evidence (each source point's distance to the target after a
    valid registration) in the score; the rest is the network's score. 0: the network's score
    alone."""
    distance_voxels: float = 2.0
    """Width (sigma) of the Gaussian that turns that distance into a score, in voxels."""

    def __post_init__(self) -> None:
        number(self, 'aligned_weight', 0.0, high=1)
        number(self, 'distance_voxels', 1e-3)


@dataclass(frozen=True)
class RegistrarConfig:
    """How real clouds are registered: one section per stage, and the seed."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    preparation: PreparationConfig = field(default_factory=PreparationConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    starts: StartsConfig = field(default_factory=StartsConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    network_turns: NetworkTurnsConfig = field(default_factory=NetworkTurnsConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    overlap: OverlapConfig = field(default_factory=OverlapConfig)
    seed: int = 0
    """Seed of random sampling and of the fixed subsets (results are repeatable)."""

    def __post_init__(self) -> None:
        for name, kind in (
            ('network', NetworkConfig),
            ('preparation', PreparationConfig),
            ('refine', RefineConfig),
            ('starts', StartsConfig),
            ('features', FeaturesConfig),
            ('network_turns', NetworkTurnsConfig),
            ('validation', ValidationConfig),
            ('overlap', OverlapConfig),
        ):
            if not isinstance(getattr(self, name), kind):
                raise InputError(
                    f'RegistrarConfig.{name} must be a {kind.__name__}, '
                    f'got {getattr(self, name)!r}'
                )
        integer(self, 'seed', 0)


def field_paths() -> tuple[str, ...]:
    """The dotted name of every field of :class:`RegistrarConfig` ('refine.max_iters', 'seed')."""
    config = RegistrarConfig()
    return tuple(
        f'{name}.{leaf.name}' if is_dataclass(section) else name
        for name, section in ((f.name, getattr(config, f.name)) for f in fields(config))
        for leaf in (fields(section) if is_dataclass(section) else (None,))
    )


def nest_dotted(values: Mapping[str, Any]) -> dict[str, Any]:
    """``{'refine.max_iters': 20, 'seed': 1}`` -> ``{'refine': {'max_iters': 20}, 'seed': 1}``;
    a mapping value is merged into its section."""
    nested: dict[str, Any] = {}
    for name, value in values.items():
        *sections, leaf = name.split('.')
        node = nested
        for section in sections:
            node = node.setdefault(section, {})
        if isinstance(value, Mapping) and isinstance(node.get(leaf), dict):
            node[leaf].update(value)
        else:
            node[leaf] = dict(value) if isinstance(value, Mapping) else value
    return nested


def config_from_dotted(values: Mapping[str, Any]) -> RegistrarConfig:
    """A :class:`RegistrarConfig` from dotted field names (:func:`nest_dotted`) and YAML values.

    Raises:
        InputError: an unknown name or a bad value.
    """
    return replace_dotted(RegistrarConfig(), values)


def replace_dotted(config: RegistrarConfig, changes: Mapping[str, Any]) -> RegistrarConfig:
    """``config`` with the dotted fields of ``changes`` replaced, e.g.
    ``replace_dotted(config, {'refine.max_iters': 20})``.

    Raises:
        InputError: an unknown name or a bad value.
    """
    data = config_to_dict(config)
    for name, value in nest_dotted(changes).items():
        if isinstance(value, dict) and isinstance(data.get(name), dict):
            data[name].update(value)
        else:
            data[name] = value
    return config_from_dict(RegistrarConfig, data)
