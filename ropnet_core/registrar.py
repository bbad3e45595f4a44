"""ROPNet as a scan aligner: real clouds of any size and scale in, a typed registration out.

``Registrar.register(source, target)`` reads top to bottom as the algorithm:

1. prepare each cloud (unless given a :class:`PreparedCloud`): clean, crop, voxelise, normals,
   network sample (:mod:`ropnet_core.preprocess`); a frame is prepared once and can be the
   source of one pair and the target of the next;
2. normalise the pair with ONE similarity into the unit sphere the network was trained in, run
   ROPNet, and bring its transform back to metres exactly (``T = S^-1 T_n S``);
3. refine with point-to-plane ICP on the dense clouds (:mod:`ropnet_core.refine`), starting from
   the network's transform or, when the caller has one (``initial``, e.g. a constant-velocity
   motion prior) and it explains more of the source, from that; when the result still leaves
   much of the source unexplained, extra starts turned around that estimate (near ones, and
   far turns about the target's principal axes for near-symmetric shapes) are tried together
   and ICP is run again from the best of them; one that then fits the pair clearly better
   replaces the estimate; so does a candidate that owes nothing to the network: Fast Global
   Registration on matched FPFH descriptors (:mod:`ropnet_core.global_registration`), refined
   the same way and kept only near enough to the network's estimate; and, last, the network's
   own estimates for copies of the source turned about its centre (one batch), refined the
   same way, and where the pair would still be rejected for its fitness, copies turned
   farther;
4. check the result: a finite rigid motion with enough inliers on geometry that constrains all
   six degrees of freedom, else ``valid`` is False with the reason. No field is ever NaN.

The last check exists because an ill-posed scene (a single plane, a corridor, the inside of a
sphere) fits with high fitness whatever the estimate does along the directions it cannot see,
so fitness alone lets the pose jump (docs/hardening.md).

Distances of the refinement and the fitness are in voxels (of the coarser of the two dense
clouds), so one configuration serves a tabletop depth camera and a street LiDAR.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ropnet_core.checkpoint import load_model
from ropnet_core.errors import InputError
from ropnet_core.global_registration import (
    descriptor_matches,
    fast_global_registration,
    fpfh_features,
    tuple_test,
)
from ropnet_core.model import ROPNet, ROPNetOutput, bf16_inference_copy, compile_network
from ropnet_core.preprocess import (
    ORIENTATIONS,
    SAMPLINGS,
    PreparedCloud,
    pair_similarity,
    prepare_cloud,
    query_workers,
    similarity_to_metric,
)
from ropnet_core.refine import (
    alignment_quality,
    condition_ratio,
    multi_start_icp,
    perturbed_starts,
    point_to_plane_icp,
    point_to_plane_information,
    principal_axes,
    turned_starts,
)

__all__ = [
    'RIGID_TOL',
    'PreparedCloud',
    'Registrar',
    'RegistrarConfig',
    'Registration',
    'native_bf16',
    'project_to_rotation',
    'rigidity_error',
]

RIGID_TOL = 1e-3
"""Largest ``|R^T R - I|`` entry (and ``|det R - 1|``) accepted as a rotation."""

FEATURE_MATCHES = ('union', 'mutual')
"""Descriptor matching modes of ``RegistrarConfig.refine_features_matches``."""


@dataclass(frozen=True)
class RegistrarConfig:
    """How real clouds are registered. Lengths in metres unless the name says voxels.

    Build it from a YAML mapping with ``config_from_dict(RegistrarConfig, data)``.
    """

    checkpoint: str | None = None
    """Checkpoint file; None = the packaged default."""
    device: str = 'cpu'
    """Torch device of the network ('cpu', 'cuda', 'cuda:1', ...)."""
    bf16: bool | None = None
    """Run the network under bf16 autocast. None = where the hardware has native bf16 matmuls
    (:func:`native_bf16`: a CUDA GPU with bf16, a CPU with AVX512-BF16 or AMX), where it is
    faster and costs no accuracy (network 9.77 vs 9.75 deg on held-out pairs, the same after
    ICP; benchmarks/bench_registrar.py); elsewhere emulated bf16 is slower than fp32."""
    compile: bool = False
    """Compile the network's CG module and transformer with ``torch.compile``
    (:func:`ropnet_core.model.compile_network`; the model is compiled in place). On the 2-core
    CPU of the benchmarks this took 18-20 % off the network (bf16 57.4 -> 46.9 ms, fp32
    66.0 -> 52.6 ms, back to back; ``benchmarks/bench_registrar.py --compile``), but the first
    registration compiles (2-20 s) and a CPU needs a C++ compiler (without one the network
    stays eager, see ``Registrar.compiled``). Off by default so that a node starts at once."""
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
    refine: bool = True
    """Point-to-plane ICP from the network's estimate."""
    refine_max_iters: int = 10
    """Most Gauss-Newton steps."""
    refine_max_corr_voxels: float = 6.0
    """ICP correspondence gate of the first (coarse) stage, in voxels; the Huber threshold is a
    third of the gate."""
    refine_final_corr_voxels: float = 2.0
    """Gate of the second (fine) stage, in voxels. 6 then 2 beat a single gate of 3 or 6 on
    every scene of benchmarks/bench_registrar.py (wide to converge, tight to ignore
    non-overlapping parts)."""
    refine_objective: str = 'symmetric'
    """'symmetric' (residuals along the mean of both normals, less bias on curved surfaces) or
    'plane' (classic point-to-plane, target normals only)."""
    refine_fitness_tolerance: float = 0.01
    """ICP's result is kept when it explains at least the share of the source that its start
    did, or nearly that share (less this) at a lower inlier RMSE; otherwise the start is kept
    (ICP slid into a minimum that explains less). The share counts points within
    ``fitness_distance_voxels``, a gate too wide to see a start a few centimetres off on a
    coarse voxel, so a start 4 cm off a still sensor's true pose lost 0.1 % of it to ICP's
    correct result and was kept (session 15); 0 keeps only results that explain no less."""
    refine_step_damping: float = 0.0
    """Levenberg-Marquardt damping of every ICP step, as a fraction of the largest eigenvalue
    of its 6x6 system (see ``refine.point_to_plane_icp``): a direction the geometry hardly
    constrains (a corridor's length, the turn about the axis of a surface of revolution) stays
    near the start instead of drifting with the noise. 0 (plain Gauss-Newton) by default:
    0.02 helped the tuning pairs but not the held-out ones, where weak directions often still
    carry the answer (model card)."""
    refine_max_points: int = 2000
    """Source points used by ICP and the fitness (a fixed random subset of the dense cloud)."""
    refine_starts: int = 8
    """Extra ICP starts around the first estimate, each turned by ``refine_start_angle_deg``
    about the moved source centroid (8 cube diagonals, then 6 face axes, then a spiral); all of
    them step together on ``refine_start_points`` source points and ICP goes on from the one
    that explains most of the pair (``refine_start_margin``). 0 = ICP from the first estimate
    only. It widens ICP's basin past the network's larger errors; the values were settled on
    pairs of the training families (benchmarks/bench_refine_pairs.py, MODEL_CARD.md)."""
    refine_start_angle_deg: float = 25.0
    """How far each extra start is turned (deg)."""
    refine_start_points: int = 200
    """Source points of the multi-start stage."""
    refine_start_iters: int = 6
    """Gauss-Newton steps of every start (at the coarse gate)."""
    refine_start_below_fitness: float = 0.7
    """The extra starts are tried only when ICP from the first estimate ends with a fitness
    below this (1 = always): consecutive frames of a sequence that fit do not pay for them.
    Sparse object scans fit below it even when aligned (0.4-0.6 on the held-out procedural
    pairs), so they always get them."""
    refine_start_candidates: int = 3
    """How many of the best-fitting extra starts (distinct end poses within reach) are refined
    to convergence like the first estimate; the registration keeps the converged pose that
    explains most of the pair. After the few steps of the multi-start stage a wrong pose can
    still fit better than the right one; converged, the right basin fitted better in nine of
    ten failures on pairs of the training families (benchmarks/bench_refine_pairs.py,
    MODEL_CARD.md)."""
    refine_start_reach_deg: float = 30.0
    """An extra start that ends farther than this from the first estimate (rotation angle,
    deg) is discarded: on a nearly symmetric shape ICP can slide a long way to a wrong pose
    that happens to fit more points."""
    refine_tight_corr_voxels: float = 3.0
    """A second ICP from the first estimate whose coarse gate is this many voxels instead of
    ``refine_max_corr_voxels`` (0 = off), tried with the extra starts; it refines the same
    start, so it replaces the first ICP whenever it scores higher (no margin). On a sparse
    partial pair the wide gate can match the parts that do not overlap to the wrong surfaces
    and drag a pose the network had within 5 deg 30 deg off, while a tight gate stays in the
    basin (MODEL_CARD.md, session 12). Equal to ``refine_max_corr_voxels`` it would repeat
    the first ICP, so it is skipped then."""
    refine_drift_penalty: float = 0.002
    """Where the first estimate's ICP, the tight-gate ICP, the near starts and the feature
    candidate are compared, each one's share of the pair explained is lowered by this much per
    degree its refined pose lies from the start (0 = off; 30 deg costs 0.06). The network's
    estimate is a prior: on a partial pair with near-symmetries ICP can slide 30 deg to a
    wrong pose that fits a few more points. Far turns keep their own margin
    (``refine_turn_margin``) instead. With the tight-gate ICP it took 512 tuning pairs of the
    training families from 2.47 to 2.04 deg mean Error(R) after refinement (MODEL_CARD.md)."""
    refine_start_margin: float = 0.05
    """An extra start replaces the first estimate only when its fitness, the mean of the
    source's on the target and the target's on the source, is higher by more than this, so a
    pair the first estimate already solves is refined exactly as without restarts."""
    refine_turn_angles_deg: tuple[float, ...] = (30.0, -30.0, 60.0, -60.0)
    """Far starts, beyond the reach of the ones above: the first estimate turned by each of
    these angles (deg) about each principal axis of the target, through the moved source
    centroid (12 starts). They step with the near starts in the same multi-start stage. A
    nearly symmetric shape fits a wrong pose there almost as well as the right one (a gear
    turned by one tooth, a bent pipe slid along its bend), and a network that picks the wrong
    one is off by 30-70 deg, out of the near starts' reach."""
    refine_turn_candidates: int = 2
    """How many of the best-fitting far starts (distinct end poses, more than 5 deg from the
    first estimate and the near candidates) are refined to convergence, after the near ones;
    0 = no far starts. They are skipped when the geometry at the current estimate is
    degenerate (``min_condition_ratio``): on a surface of revolution every turn about its axis
    fits, and a flipped pose can fit better than the right one."""
    refine_turn_margin: float = 0.1
    """A far candidate replaces the current estimate only when it explains more of the pair
    (as for ``refine_start_margin``) by more than this: a jump of 30 deg or more needs more
    evidence than a nearby correction. One that explains less than the current estimate minus
    this after the multi-start stage is not refined at all (it would have to gain twice the
    margin in ICP's last steps). On pairs of the training families, wrong far poses
    (a table turned over, a lamp) won by 0.05-0.07 with a margin of 0.05, while right ones
    gained 0.11-0.27 (MODEL_CARD.md)."""
    network_turns: int = 6
    """Extra network passes on copies of the source turned by ``network_turn_deg`` about its
    centroid (the axes of ``refine.perturbed_starts``), run as one batch where the estimate
    refined so far still explains less of the pair than ``refine_start_below_fitness``; 0 =
    off. The network's error depends on how the source happens to be posed: where it is
    20-30 deg off, a turned copy often lands in the right basin. Tried after the near and far
    starts and the feature candidate, last: tried first, a copy's estimate could win on a pair
    the feature candidate solves better (five such pairs of 384 of the training families,
    MODEL_CARD.md)."""
    network_turn_deg: float = 30.0
    """How far each copy of ``network_turns`` is turned (deg)."""
    network_turn_candidates: int = 2
    """How many of the turned copies' estimates (those that explain most of the pair as they
    are, distinct by more than 2 deg from each other and from the first estimate) are refined
    to convergence."""
    network_turn_margin: float = 0.02
    """A turned copy's refined estimate replaces the current one when it explains more of the
    pair by more than this, its drift (``refine_drift_penalty``) counted from its own network
    estimate: it is a network estimate as much as the first one is."""
    rescue_turn_deg: float = 60.0
    """Where the registration would still be invalid for its fitness (below ``min_fitness``)
    after every stage above, the network runs once more on ``network_turns`` copies of the
    source turned this far (deg), and their estimates are refined and compared exactly as
    those of ``network_turns`` (``candidate`` 'rescue'), one winning only where it also brings
    the fitness to ``min_fitness``; 0 = off (equal to ``network_turn_deg``, it is skipped where
    those copies already ran). The network is sometimes 40-60 deg off on a pair, out of reach
    of the 30 deg copies; only pairs that would otherwise be rejected pay for it (MODEL_CARD.md,
    session 21)."""
    refine_features: bool = True
    """A candidate from matched surface descriptors, independent of the network's estimate:
    FPFH features of both dense clouds, nearest descriptors both ways filtered by FGR's tuple
    test, and Fast Global Registration (:mod:`ropnet_core.global_registration`). Tried after
    the near and far starts, where the pair is still below ``refine_start_below_fitness``;
    refined like them, it replaces the estimate when it explains more of the pair by
    ``refine_start_margin`` (ending within ``refine_start_reach_deg`` of the first estimate)
    or by ``refine_turn_margin`` (farther, up to ``refine_features_reach_deg``). It reaches
    the right basin where the network is 10-40 deg off."""
    refine_features_radii_voxels: tuple[float, ...] = (6.0,)
    """FPFH neighbourhood radii, in voxels: one set of descriptors (and FGR estimate per
    matching mode) per radius."""
    refine_features_matches: tuple[str, ...] = ('union',)
    """How descriptors are matched, for each radius: 'union' (every point's nearest
    descriptor in the other cloud, both ways) and / or 'mutual' (only pairs that are each
    other's nearest); each mode gives one FGR estimate. On 1,024 pairs of the training
    families, radii (6, 9) with both modes and two estimates refined gave 2.33 deg mean
    against 2.40 for the default (paired 95 % interval -0.22 to +0.13) for a third more time
    per pair (MODEL_CARD.md)."""
    refine_features_candidates: int = 1
    """How many of the FGR estimates (those that explain most of the pair as they are,
    distinct by more than 1 deg) are refined to convergence and compared with the estimate."""
    refine_features_max_neighbors: int = 100
    """Most neighbours of an FPFH neighbourhood."""
    refine_features_max_points: int = 2000
    """Descriptors are computed and matched on a fixed random subset of at most this many
    dense points of each cloud (bounds the time on large frames)."""
    refine_features_corr_voxels: float = 1.0
    """FGR's final robust-kernel scale, in voxels."""
    refine_features_reach_deg: float = 75.0
    """The feature candidate is discarded when it ends farther than this from the first
    estimate (deg): on a shape with a symmetry a flipped pose (about 180 deg away) can fit
    better than the right one, while the network is rarely that far off."""
    min_fitness: float = 0.3
    """A registration with a smaller inlier fraction is invalid."""
    min_condition_ratio: float = 0.02
    """A registration whose point-to-plane information matrix has a smallest / largest
    eigenvalue ratio below this is invalid (degenerate geometry); 0 = off. The ill-posed scenes
    of test/test_hardening_node.py give <= 0.013 (corridor), well-posed rooms >= 0.08 and the
    simulated street's frames 0.027-0.06 (docs/hardening.md)."""
    fitness_distance_voxels: float = 1.0
    """A moved source point within this many voxels of the target is an inlier."""
    num_iters: int | None = None
    """TFMR iterations; None = the model's test-time default (2)."""
    seed: int = 0
    """Seed of random sampling and of the ICP subset (results are repeatable)."""

    def __post_init__(self) -> None:
        def number(name: str, low: float, allow_none: bool = False) -> None:
            value = getattr(self, name)
            if value is None and allow_none:
                return
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not np.isfinite(value)
                or value < low
            ):
                raise InputError(
                    f'RegistrarConfig.{name} must be a number >= {low}, got {value!r}'
                )

        def integer(name: str, low: int, allow_none: bool = False) -> None:
            value = getattr(self, name)
            if value is None and allow_none:
                return
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise InputError(
                    f'RegistrarConfig.{name} must be an integer >= {low}, got {value!r}'
                )

        def numbers(name: str, positive: bool) -> None:
            value = getattr(self, name)
            if not isinstance(value, tuple) or not all(
                isinstance(v, (int, float))
                and not isinstance(v, bool)
                and np.isfinite(v)
                and (v > 0 or not positive)
                for v in value
            ):
                kind = 'positive' if positive else 'finite'
                raise InputError(
                    f'RegistrarConfig.{name} must be a tuple of {kind} numbers, got {value!r}'
                )

        if self.checkpoint is not None and not isinstance(self.checkpoint, str):
            raise InputError(
                f'RegistrarConfig.checkpoint must be a path or None, got {self.checkpoint!r}'
            )
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as err:
            raise InputError(
                f'RegistrarConfig.device {self.device!r} is not a torch device'
            ) from err
        if self.sampling not in SAMPLINGS:
            raise InputError(
                f'RegistrarConfig.sampling must be one of {SAMPLINGS}, got {self.sampling!r}'
            )
        if self.orient_normals not in ORIENTATIONS:
            raise InputError(
                f'RegistrarConfig.orient_normals must be one of {ORIENTATIONS}, '
                f'got {self.orient_normals!r}'
            )
        if self.refine_objective not in ('symmetric', 'plane'):
            raise InputError(
                f"RegistrarConfig.refine_objective must be 'symmetric' or 'plane', "
                f'got {self.refine_objective!r}'
            )
        if self.bf16 is not None and not isinstance(self.bf16, bool):
            raise InputError('RegistrarConfig.bf16 must be a bool or None (auto)')
        for name in ('refine', 'compile', 'refine_features'):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f'RegistrarConfig.{name} must be a bool')
        integer('num_points', 8)
        integer('max_dense_points', 8)
        integer('normal_neighbors', 3)
        integer('min_points', 8)
        integer('refine_max_iters', 0)
        integer('refine_max_points', 8)
        integer('refine_starts', 0)
        integer('refine_start_points', 8)
        integer('refine_start_iters', 1)
        integer('refine_start_candidates', 1)
        integer('refine_turn_candidates', 0)
        number('refine_turn_margin', 0.0)
        integer('refine_features_candidates', 1)
        integer('network_turns', 0)
        integer('network_turn_candidates', 1)
        number('network_turn_deg', 0.0)
        number('network_turn_margin', 0.0)
        number('rescue_turn_deg', 0.0)
        numbers('refine_features_radii_voxels', positive=True)
        if not isinstance(self.refine_features_matches, tuple) or not all(
            m in FEATURE_MATCHES for m in self.refine_features_matches
        ):
            raise InputError(
                'RegistrarConfig.refine_features_matches must be a tuple of '
                f'{FEATURE_MATCHES}, got {self.refine_features_matches!r}'
            )
        integer('refine_features_max_neighbors', 1)
        integer('refine_features_max_points', 8)
        number('refine_features_corr_voxels', 1e-6)
        number('refine_features_reach_deg', 0.0)
        numbers('refine_turn_angles_deg', positive=False)
        number('refine_start_angle_deg', 0.0)
        number('refine_start_margin', 0.0)
        number('refine_start_reach_deg', 0.0)
        number('refine_start_below_fitness', 0.0)
        integer('num_iters', 1, allow_none=True)
        integer('seed', 0)
        number('voxel_size_m', 0.0, allow_none=True)
        number('voxel_auto_fraction', 1e-6)
        number('min_range_m', 0.0)
        number('max_range_m', 0.0)
        number('refine_max_corr_voxels', 1e-6)
        number('refine_final_corr_voxels', 1e-6)
        number('refine_tight_corr_voxels', 0.0)
        number('refine_drift_penalty', 0.0)
        number('fitness_distance_voxels', 1e-6)
        number('min_fitness', 0.0)
        number('min_condition_ratio', 0.0)
        number('refine_step_damping', 0.0)
        number('refine_fitness_tolerance', 0.0)
        for name in ('min_fitness', 'min_condition_ratio', 'refine_fitness_tolerance'):
            if getattr(self, name) > 1:
                raise InputError(
                    f'RegistrarConfig.{name} must be in [0, 1], got {getattr(self, name)}'
                )
        if self.max_range_m and self.max_range_m <= self.min_range_m:
            raise InputError(
                f'RegistrarConfig.max_range_m ({self.max_range_m}) must exceed '
                f'min_range_m ({self.min_range_m})'
            )


@dataclass(frozen=True, eq=False)
class Registration:
    """Result of :meth:`Registrar.register`.

    Attributes:
        T_target_source: (4, 4) float64 rigid transform mapping source points into the target
            frame (m); identity when no estimate could be made.
        overlap_score: (N_input,) float32 in [0, 1], the network's overlap score of every input
            source point (that of its nearest network point); 0 for dropped points.
        representative_idx: (K,) int64 indices into the input source cloud of the points the
            network kept as representative overlapping points (one input point per kept
            network point).
        fitness: fraction of the (subset of) dense source points within
            ``fitness_distance_voxels`` of the target after alignment, in [0, 1].
        inlier_rmse: RMS distance of those inliers (m); ``inf`` without inliers.
        timings_s: seconds per stage: ``prepare`` (spent in this call), ``network``,
            ``refine``, ``total``; and ``features``, ``network_turns`` and ``rescue``, the
            parts of ``refine`` that computed the feature candidate and ran the network on the
            turned copies of the source (``network_turn_deg``, ``rescue_turn_deg``), when they
            ran.
        valid: True when the transform is a finite rigid motion with enough inliers and the
            geometry is not degenerate.
        reason: why ``valid`` is False ('' otherwise).
        T_coarse: (4, 4) float64 the network's estimate before refinement (m).
        start: where the refinement started: ``'network'`` (``T_coarse``) or ``'initial'`` (the
            caller's guess, which had the higher fitness).
        restarted: True when one of the extra starts around that estimate
            (``refine_starts``, ``refine_turn_candidates``), the network's estimate from a
            turned copy of the source (``network_turns``, ``rescue_turn_deg``) or the feature
            candidate (``refine_features``), refined, explained clearly more of the pair and
            replaced it.
        candidate: which estimate the returned one was refined from: ``'first'`` (``start``),
            ``'tight'`` (``start`` with the tight gate, ``refine_tight_corr_voxels``), ``'near'``
            or ``'far'`` (an extra start), ``'network_turn'`` or ``'rescue'`` (the network's
            estimate for a copy turned ``network_turn_deg`` or ``rescue_turn_deg``) or
            ``'features'`` (the feature candidate).
        condition_ratio: smallest / largest eigenvalue of the point-to-plane information
            matrix at the returned transform (rotation scaled by the RMS arm, so no unit), in
            [0, 1]; near 0 when a direction is unconstrained, 0 when nothing could be measured.
    """

    T_target_source: np.ndarray
    overlap_score: np.ndarray
    representative_idx: np.ndarray
    fitness: float
    inlier_rmse: float
    timings_s: dict[str, float]
    valid: bool
    reason: str = ''
    T_coarse: np.ndarray = field(default_factory=lambda: np.eye(4))
    condition_ratio: float = 0.0
    start: str = 'network'
    restarted: bool = False
    candidate: str = 'first'


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` runs bf16 matmuls natively (faster than fp32).

    CUDA: ``torch.cuda.is_bf16_supported()``. CPU: AVX512-BF16 or AMX tiles, as torch's CPU
    feature probes report them; False when the probes are unavailable.
    """
    if device.type == 'cuda':
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != 'cpu':
        return False
    probes = [
        getattr(torch.cpu, name, None)
        for name in ('_is_avx512_bf16_supported', '_is_amx_tile_supported')
    ]
    return any(bool(probe()) for probe in probes if callable(probe))


def rigidity_error(T: np.ndarray) -> float:
    """Largest deviation of ``T`` from a rigid motion (orthonormality, det, last row); inf if
    any entry is not finite."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return float('inf')
    R = T[:3, :3]
    return float(
        max(
            np.abs(R.T @ R - np.eye(3)).max(),
            abs(np.linalg.det(R) - 1.0),
            np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max(),
        )
    )


def project_to_rotation(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation block replaced by the nearest rotation (SVD, det +1)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = U @ D @ Vt
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


def _rotation_angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Angle (deg) of the rotation between the rotation blocks of two (4, 4) transforms."""
    cosine = (np.trace(T_a[:3, :3] @ T_b[:3, :3].T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def _fixed_subset(count: int, size: int, seed: int) -> np.ndarray | slice:
    """(size,) indices of a repeatable random subset of ``count`` points; all of them (a slice,
    so nothing is copied) when there are no more than ``size``."""
    if count <= size:
        return slice(None)
    return np.random.default_rng(seed).choice(count, size, replace=False)


class Registrar:
    """Registers real point clouds with ROPNet and point-to-plane ICP.

    Args:
        config: behaviour; None = defaults.
        model: the network to use (moved to ``config.device`` and put in eval mode; under
            bf16 a copy with bf16 linear weights is run, :func:`bf16_inference_copy`; compiled
            with ``config.compile``); None loads ``config.checkpoint`` (or the packaged
            default).

    Raises:
        CheckpointError: ``model`` is None and the checkpoint is missing or does not match.
    """

    def __init__(self, config: RegistrarConfig | None = None, model: ROPNet | None = None) -> None:
        self.config = config or RegistrarConfig()
        self.device = torch.device(self.config.device)
        if model is None:
            model = load_model(self.config.checkpoint, device=self.device)
        self.bf16 = native_bf16(self.device) if self.config.bf16 is None else self.config.bf16
        """Whether the network runs under bf16 autocast (``config.bf16`` resolved)."""
        model = model.to(self.device).eval()
        self.model = bf16_inference_copy(model) if self.bf16 else model
        """The network run; under bf16 a copy with bf16 linear weights (the same results,
        no per-call weight casts)."""
        self.compiled = self.config.compile and compile_network(self.model, self.device)
        """Whether the network was compiled (``config.compile`` and a compiler available)."""

    def warm_up(self) -> float:
        """Run the network once on a random pair of ``num_points`` points, so that a compiled
        network (``config.compile``) compiles now and not on the first real frame.

        Inductor specialises on the point count: frames that keep fewer than ``num_points``
        points after downsampling compile once more (then with dynamic sizes).

        Returns:
            Seconds it took (compilation included).
        """
        rng = np.random.default_rng(self.config.seed)
        pair = []
        for _ in range(2):
            points = rng.normal(size=(self.config.num_points, 3))
            points /= np.linalg.norm(points, axis=1).max()
            normals = rng.normal(size=points.shape)
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
            pair.append(
                torch.from_numpy(np.concatenate([points, normals], axis=1).astype(np.float32))[
                    None
                ].to(self.device)
            )
        start = time.perf_counter()
        self._forward(pair[0], pair[1])
        return time.perf_counter() - start

    def prepare(self, cloud: np.ndarray) -> PreparedCloud:
        """Preprocess one frame for use as source or target (reusable).

        Args:
            cloud: (N, 3) xyz or (N, 6) xyz + unit normals (m), in the sensor frame.

        Raises:
            InputError: wrong shape (e.g. (N, 4)) or dtype, or too few usable points (empty,
                all NaN, out of range, coincident or collinear).
        """
        c = self.config
        return prepare_cloud(
            cloud,
            num_points=c.num_points,
            sampling=c.sampling,
            voxel_size_m=c.voxel_size_m,
            voxel_auto_fraction=c.voxel_auto_fraction,
            max_dense_points=c.max_dense_points,
            min_range_m=c.min_range_m,
            max_range_m=c.max_range_m,
            normal_neighbors=c.normal_neighbors,
            orient_normals=c.orient_normals,
            min_points=c.min_points,
            seed=c.seed,
        )

    def register(
        self,
        source: np.ndarray | PreparedCloud,
        target: np.ndarray | PreparedCloud,
        initial: np.ndarray | None = None,
    ) -> Registration:
        """Estimate ``T_target_source`` (see the module docstring).

        Args:
            source: the cloud to move, (N, 3) / (N, 6) array or :class:`PreparedCloud`.
            target: the reference cloud, likewise.
            initial: optional (4, 4) rigid guess of ``T_target_source`` (m), e.g. the last
                relative motion of a sequence. The refinement starts from it instead of the
                network's estimate when it explains more of the source (higher fitness); the
                network still runs and ``T_coarse`` is its estimate.

        Returns:
            :class:`Registration`; an unusable estimate comes back with ``valid`` False.

        Raises:
            InputError: an array cannot be prepared (see :meth:`prepare`), or ``initial`` is
                not a finite (4, 4) rigid transform.
        """
        start = time.perf_counter()
        timings: dict[str, float] = {}
        cfg = self.config
        if initial is not None:
            initial = np.asarray(initial, dtype=np.float64)
            if rigidity_error(initial) > RIGID_TOL:
                raise InputError(
                    'initial must be a finite (4, 4) rigid transform, got '
                    f'{np.array2string(initial, precision=3)}'
                )
            initial = project_to_rotation(initial)

        # Prepare (work already done for a PreparedCloud is not repeated).
        src = source if isinstance(source, PreparedCloud) else self.prepare(source)
        tgt = target if isinstance(target, PreparedCloud) else self.prepare(target)
        timings['prepare'] = time.perf_counter() - start

        # Network on the pair under one similarity, its transform back in metres.
        tick = time.perf_counter()
        T_normalised, overlap, representative, centre, scale = self._run_network(src, tgt)
        T_coarse = similarity_to_metric(T_normalised, centre, scale)
        timings['network'] = time.perf_counter() - tick
        overlap_ok = bool(np.isfinite(overlap).all())
        overlap = np.clip(np.nan_to_num(overlap, nan=0.0), 0.0, 1.0).astype(np.float32)
        overlap_score = src.input_values(overlap)
        representative_idx = src.dense_to_input[src.sample_idx[representative]]

        # The network's estimate as a rotation, or None when it is not a rigid motion.
        T_network = (
            project_to_rotation(T_coarse) if rigidity_error(T_coarse) <= RIGID_TOL else None
        )
        start_name = 'network'
        restarted = False
        winner = 'first'

        def result(
            T: np.ndarray, fitness: float, rmse: float, reason: str, ratio: float = 0.0
        ) -> Registration:
            timings['total'] = time.perf_counter() - start
            return Registration(
                T_target_source=T,
                overlap_score=overlap_score,
                representative_idx=representative_idx,
                fitness=fitness,
                inlier_rmse=rmse,
                timings_s=timings,
                valid=not reason,
                reason=reason,
                T_coarse=np.eye(4) if T_network is None else T_network,
                condition_ratio=ratio,
                start=start_name,
                restarted=restarted,
                candidate=winner,
            )

        if T_network is None and initial is None:
            timings['refine'] = 0.0
            return result(
                np.eye(4),
                0.0,
                float('inf'),
                'the network returned a non-finite or non-rigid transform',
            )

        # Refinement on the dense clouds; distances in voxels of the coarser cloud.
        tick = time.perf_counter()
        voxel = max(src.voxel_size_m, tgt.voxel_size_m)
        fitness_dist = cfg.fitness_distance_voxels * voxel
        final_gate = cfg.refine_final_corr_voxels * voxel
        icp_subset = self._icp_subset(src)
        icp_source = src.points[icp_subset]
        T = T_network
        if initial is not None:
            # The caller's guess wins when more of the source lands on the target from it.
            if T_network is None:
                T, start_name = initial, 'initial'
            else:
                network_fit = alignment_quality(icp_source, tgt.tree, T_network, fitness_dist)
                initial_fit = alignment_quality(icp_source, tgt.tree, initial, fitness_dist)
                if (initial_fit[0], -initial_fit[1]) > (network_fit[0], -network_fit[1]):
                    T, start_name = initial, 'initial'
        T_start = T

        def information_at(T: np.ndarray) -> np.ndarray:
            # The point-to-plane information matrix at ``T`` with the final ICP gate.
            return point_to_plane_information(
                icp_source,
                tgt.points,
                tgt.normals,
                T,
                max_corr_dist=final_gate,
                target_tree=tgt.tree,
            )

        information = None
        if cfg.refine and cfg.refine_max_iters > 0:
            T, fitness, rmse, information = self._refine(src, tgt, icp_subset, T)
            # Extra starts only where ICP from the first estimate left much of the frame
            # unexplained (dense consecutive frames that fit do not pay for them). Each
            # candidate is refined like the first estimate and must then explain clearly more
            # of the pair than it (``refine_start_margin``; a near candidate after a winning
            # one only has to beat that one); a far one, more than the best so far by
            # ``refine_turn_margin``. No far starts on degenerate geometry.
            # A tight gate equal to the wide one would repeat the first ICP exactly.
            tight = (
                cfg.refine_tight_corr_voxels > 0
                and cfg.refine_tight_corr_voxels != cfg.refine_max_corr_voxels
            )
            if (
                cfg.refine_starts > 0
                or cfg.refine_turn_candidates > 0
                or tight
                or cfg.network_turns > 0
                or cfg.refine_features
            ) and fitness < cfg.refine_start_below_fitness:
                if information is None:
                    information = information_at(T)
                turns = condition_ratio(information) >= cfg.min_condition_ratio
                near, far, far_fit = self._start_candidates(src, tgt, icp_subset, T_start, turns)
                # (start, kind, fitness after the multi-start stage, coarse gate in voxels)
                tries: list[tuple[np.ndarray, str, float, float | None]] = (
                    [(T_start, 'tight', 0.0, cfg.refine_tight_corr_voxels)] if tight else []
                )
                tries += [(c, 'near', 0.0, None) for c in near]
                tries += [(c, 'far', f, None) for c, f in zip(far, far_fit)]

                def drift(T_candidate: np.ndarray) -> float:
                    # The network's estimate is a prior: a pose that ended far from the start
                    # needs more evidence (``refine_drift_penalty``).
                    return cfg.refine_drift_penalty * _rotation_angle_deg(T_candidate, T_start)

                # ``explained``: how much of the pair the current estimate explains; ``score``:
                # that less its drift, what the first estimate, the tight-gate ICP, the near
                # starts and the feature candidate are compared on. A far turn is a jump that
                # its own margin already prices, so it is judged on ``explained``.
                explained = (
                    self._pair_fitness(src, tgt, T, fitness)
                    if tries or cfg.refine_features or cfg.network_turns
                    else 0.0
                )
                score = explained - drift(T)
                for candidate, kind, before, gate in tries:
                    if kind == 'far' and before < explained - cfg.refine_turn_margin:
                        continue  # too far behind to end clearly ahead: not worth refining
                    refined = self._refine(src, tgt, icp_subset, candidate, gate)
                    candidate_explained = self._pair_fitness(src, tgt, refined[0], refined[1])
                    candidate_score = candidate_explained - drift(refined[0])
                    if kind == 'far':
                        wins = candidate_explained > explained + cfg.refine_turn_margin
                    else:
                        # The tight-gate ICP refines the same start as the first: no margin.
                        # A near start must beat the first estimate (or the tight one) by the
                        # start margin, one after a winning near start only that one.
                        margin = (
                            0.0
                            if kind == 'tight' or winner in ('near', 'far')
                            else cfg.refine_start_margin
                        )
                        wins = candidate_score > score + margin
                    if wins:
                        score, restarted, winner = candidate_score, True, kind
                        explained = candidate_explained
                        T, fitness, rmse, information = refined
                if cfg.refine_features and explained < cfg.refine_start_below_fitness:
                    tock = time.perf_counter()
                    estimates = self.feature_candidates(src, tgt)
                    if len(estimates) > cfg.refine_features_candidates:
                        # Ranked as they are: FGR's estimates are already converged, and the
                        # coarse steps of the multi-start stage would move the right ones off
                        # the truth (partial overlap).
                        estimates = self._best_distinct(
                            src, tgt, icp_source, estimates, cfg.refine_features_candidates, 1.0
                        )
                    timings['features'] = time.perf_counter() - tock
                    for candidate in estimates:
                        refined = self._refine(src, tgt, icp_subset, candidate)
                        candidate_explained = self._pair_fitness(src, tgt, refined[0], refined[1])
                        candidate_score = candidate_explained - drift(refined[0])
                        # As for the extra starts: a near pose must explain more of the pair by
                        # the start margin, a far one (a jump) by the turn margin.
                        jump = _rotation_angle_deg(refined[0], T_start)
                        margin = (
                            cfg.refine_start_margin
                            if jump <= cfg.refine_start_reach_deg
                            else cfg.refine_turn_margin
                        )
                        if (
                            candidate_score > score + margin
                            and jump <= cfg.refine_features_reach_deg
                        ):
                            score, restarted, winner = candidate_score, True, 'features'
                            explained = candidate_explained
                            T, fitness, rmse, information = refined
                # The network on turned copies of the source: 30 deg ones where the pair still
                # fits poorly, then farther ones only where it would be rejected for its
                # fitness (not again at an angle already run). A copy's drift is counted from
                # its own network estimate.
                stages = (
                    (cfg.network_turn_deg, 'network_turn', 'network_turns'),
                    (cfg.rescue_turn_deg, 'rescue', 'rescue'),
                )
                turned: list[float] = []
                for angle, kind, timing in stages:
                    if kind == 'network_turn':
                        wanted = explained < cfg.refine_start_below_fitness
                    else:
                        wanted = angle > 0 and fitness < cfg.min_fitness and angle not in turned
                    if not cfg.network_turns or not wanted:
                        continue
                    turned.append(angle)
                    tock = time.perf_counter()
                    chosen = self._best_distinct(
                        src,
                        tgt,
                        icp_source,
                        self.network_turn_estimates(src, tgt, angle),
                        cfg.network_turn_candidates,
                        2.0,
                        apart_from=T_start,
                    )
                    timings[timing] = time.perf_counter() - tock
                    for candidate in chosen:
                        refined = self._refine(src, tgt, icp_subset, candidate)
                        candidate_explained = self._pair_fitness(src, tgt, refined[0], refined[1])
                        candidate_score = (
                            candidate_explained
                            - cfg.refine_drift_penalty * _rotation_angle_deg(refined[0], candidate)
                        )
                        # A rescue is of use only where it makes the pair acceptable.
                        if candidate_score > score + cfg.network_turn_margin and (
                            kind != 'rescue' or refined[1] >= cfg.min_fitness
                        ):
                            score, restarted, winner = candidate_score, True, kind
                            explained = candidate_explained
                            T, fitness, rmse, information = refined
        else:
            fitness, rmse = alignment_quality(icp_source, tgt.tree, T, fitness_dist)
        if information is None:
            # Not refined (or refinement discarded): the same matrix at the kept estimate, with
            # the final ICP gate, so the degeneracy check does not depend on ``refine``.
            information = information_at(T)
        ratio = condition_ratio(information)
        timings['refine'] = time.perf_counter() - tick

        # Validity.
        reason = ''
        if not overlap_ok:
            reason = 'the network returned non-finite overlap scores'
        elif fitness < cfg.min_fitness:
            reason = (
                f'fitness {fitness:.3f} < min_fitness {cfg.min_fitness} '
                f'(inliers within {fitness_dist:.3g} m)'
            )
        elif ratio < cfg.min_condition_ratio:
            reason = (
                f'degenerate geometry: the matched surfaces leave a motion unconstrained '
                f'(plane, corridor, sphere?), condition ratio {ratio:.2g} < '
                f'min_condition_ratio {cfg.min_condition_ratio}'
            )
        return result(project_to_rotation(T), float(fitness), float(rmse), reason, ratio)

    def network_input(
        self, source: PreparedCloud, target: PreparedCloud
    ) -> tuple[torch.Tensor, torch.Tensor, np.ndarray, float]:
        """The pair as the network sees it: both samples under one similarity.

        Returns:
            ``(src (1, K, 6), tgt (1, K', 6))`` float32 tensors on the device, and the
            similarity's ``centre`` (3,) (m) and ``scale`` (1/m).
        """
        src, tgt = source.sample, target.sample  # (K, 6) each, gathered once
        centre, scale = pair_similarity(src[:, :3], tgt[:, :3])

        def normalised(sample: np.ndarray) -> torch.Tensor:
            sample[:, :3] = (sample[:, :3] - centre) * scale
            return torch.from_numpy(sample.astype(np.float32))[None].to(self.device)

        return normalised(src), normalised(tgt), centre, scale

    def _run_network(
        self, source: PreparedCloud, target: PreparedCloud
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
        """(T_n (4, 4), overlap (K,), representative (R,) indices into the sample, centre,
        scale)."""
        src, tgt, centre, scale = self.network_input(source, target)
        out = self._forward(src, tgt)
        T_normalised = out.T_target_source[0].double().cpu().numpy()
        overlap = out.overlap_src[0].float().cpu().numpy()
        representative = out.representative_idx[0].cpu().numpy().astype(np.int64)
        return T_normalised, overlap, representative, centre, scale

    def network_turn_estimates(
        self, source: PreparedCloud, target: PreparedCloud, angle_deg: float | None = None
    ) -> np.ndarray:
        """The network's estimates from ``network_turns`` copies of the source sample, each
        turned by ``angle_deg`` (default ``network_turn_deg``) about its centroid, in one
        batch.

        Returns:
            (H, 4, 4) rigid estimates of ``T_target_source`` (m), the turn undone; H may be
            less than ``network_turns`` (a non-rigid estimate is dropped).
        """
        cfg = self.config
        src, tgt, centre, scale = self.network_input(source, target)
        sample = src[0].double().cpu().numpy()
        turns = perturbed_starts(
            np.eye(4),
            sample[:, :3].mean(axis=0),
            cfg.network_turns,
            np.deg2rad(cfg.network_turn_deg if angle_deg is None else angle_deg),
        )[1:]  # (H, 4, 4)
        rotations = turns[:, :3, :3]
        turned = np.concatenate(
            [
                sample[None, :, :3] @ rotations.transpose(0, 2, 1) + turns[:, None, :3, 3],
                sample[None, :, 3:] @ rotations.transpose(0, 2, 1),
            ],
            axis=2,
        )
        # One target for every copy: encoded and run through the transformer once.
        out = self._forward(torch.from_numpy(turned.astype(np.float32)).to(self.device), tgt)
        estimates = []
        for T_turned, turn in zip(out.T_target_source.double().cpu().numpy(), turns):
            T = similarity_to_metric(T_turned @ turn, centre, scale)
            if rigidity_error(T) <= RIGID_TOL:
                estimates.append(project_to_rotation(T))
        return np.array(estimates).reshape(-1, 4, 4)

    def _forward(self, src: torch.Tensor, tgt: torch.Tensor) -> ROPNetOutput:
        """The network on (B, K, 6) normalised clouds: inference mode, bf16 autocast as
        configured, no target overlap."""
        with (
            torch.inference_mode(),
            torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16),
        ):
            return self.model(src, tgt, num_iters=self.config.num_iters, target_overlap=False)

    def _refine(
        self,
        source: PreparedCloud,
        target: PreparedCloud,
        icp_subset: np.ndarray | slice,
        T: np.ndarray,
        max_corr_voxels: float | None = None,
    ) -> tuple[np.ndarray, float, float, np.ndarray | None]:
        """Point-to-plane ICP from ``T`` on the dense clouds, its coarse gate
        ``max_corr_voxels`` (default ``refine_max_corr_voxels``).

        Returns:
            ``(T (4, 4), fitness, inlier RMSE, information (6, 6) or None)``: ICP's result, or
            ``T`` itself with its quality and no information matrix when ICP slid into a
            minimum that explains less of the source (beyond ``refine_fitness_tolerance``, or
            within it without a lower inlier RMSE) or left the rotations.
        """
        cfg = self.config
        voxel = max(source.voxel_size_m, target.voxel_size_m)
        icp = point_to_plane_icp(
            source.points[icp_subset],
            target.points,
            target.normals,
            T,
            max_corr_dist=(
                cfg.refine_max_corr_voxels if max_corr_voxels is None else max_corr_voxels
            )
            * voxel,
            final_corr_dist=cfg.refine_final_corr_voxels * voxel,
            fitness_dist=cfg.fitness_distance_voxels * voxel,
            max_iters=cfg.refine_max_iters,
            target_tree=target.tree,
            source_normals=source.normals[icp_subset]
            if cfg.refine_objective == 'symmetric'
            else None,
            step_damping=cfg.refine_step_damping,
        )
        explains_as_much = icp.fitness >= icp.initial_fitness or (
            icp.fitness >= icp.initial_fitness - cfg.refine_fitness_tolerance
            and icp.inlier_rmse < icp.initial_rmse
        )
        if explains_as_much and rigidity_error(icp.T_target_source) < RIGID_TOL:
            return icp.T_target_source, icp.fitness, icp.inlier_rmse, icp.information
        return T, icp.initial_fitness, icp.initial_rmse, None

    def _start_candidates(
        self,
        source: PreparedCloud,
        target: PreparedCloud,
        icp_subset: np.ndarray | slice,
        T: np.ndarray,
        turns: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The extra starts worth refining: end poses of the multi-start stage around ``T``.

        The ``refine_starts`` near copies of ``T`` (turned by ``refine_start_angle_deg``) and,
        with ``turns``, the far ones of ``refine_turn_angles_deg`` step together on
        ``refine_start_points`` source points. The end poses are ranked by how much of the
        pair they explain (the source on the target and the target on the source, as a wrong
        pose on a shape with near-symmetries can cover one side well). Near: the best
        ``refine_start_candidates`` distinct ones (more than 1 deg apart) within
        ``refine_start_reach_deg`` of ``T``. Far: the best ``refine_turn_candidates`` more than
        5 deg from ``T``, the near ones and each other.

        Returns:
            ``(near (C, 4, 4), far (F, 4, 4), far_fitness (F,))``: rigid transforms, best
            first, and how much of the pair each far one explains after the multi-start
            stage; C, F may be 0.
        """
        cfg = self.config
        points = source.points[icp_subset]
        points = points[_fixed_subset(points.shape[0], cfg.refine_start_points, cfg.seed + 1)]
        pivot = T[:3, :3] @ points.mean(axis=0) + T[:3, 3]
        starts = perturbed_starts(
            T, pivot, cfg.refine_starts, np.deg2rad(cfg.refine_start_angle_deg)
        )[1:]
        if turns and cfg.refine_turn_candidates:
            starts = np.concatenate(
                [
                    starts,
                    turned_starts(
                        T,
                        pivot,
                        principal_axes(target.points),
                        np.deg2rad(cfg.refine_turn_angles_deg),
                    ),
                ]
            )
        if not len(starts):
            return np.zeros((0, 4, 4)), np.zeros((0, 4, 4)), np.zeros(0)
        moved, fitness, ranked = self._multi_start(source, target, icp_subset, starts)
        near: list[np.ndarray] = []
        for index in ranked:
            pose = moved[index]
            if (
                len(near) < cfg.refine_start_candidates
                and index < cfg.refine_starts
                and _rotation_angle_deg(pose, T) <= cfg.refine_start_reach_deg
                and all(_rotation_angle_deg(pose, other) >= 1.0 for other in near)
            ):
                near.append(project_to_rotation(pose))
        far: list[np.ndarray] = []
        far_fitness: list[float] = []
        for index in ranked:
            pose = moved[index]
            if (
                len(far) < cfg.refine_turn_candidates
                and index >= cfg.refine_starts
                and all(_rotation_angle_deg(pose, other) >= 5.0 for other in [T, *near, *far])
            ):
                far.append(project_to_rotation(pose))
                far_fitness.append(float(fitness[index]))
        return (
            np.array(near).reshape(-1, 4, 4),
            np.array(far).reshape(-1, 4, 4),
            np.array(far_fitness),
        )

    def _multi_start(
        self,
        source: PreparedCloud,
        target: PreparedCloud,
        icp_subset: np.ndarray | slice,
        starts: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """The multi-start stage: ``refine_start_iters`` coarse ICP steps of every (H, 4, 4)
        start together on ``refine_start_points`` source points.

        Returns:
            ``(moved (H, 4, 4), fitness (H,), ranked)``: the end poses, how much of the pair
            each explains (the source on the target and the target on the source, averaged)
            and the indices of the rigid ones, best first.
        """
        cfg = self.config
        voxel = max(source.voxel_size_m, target.voxel_size_m)
        points = source.points[icp_subset]
        normals = source.normals[icp_subset]
        chosen = _fixed_subset(points.shape[0], cfg.refine_start_points, cfg.seed + 1)
        moved, fitness, rmse = multi_start_icp(
            points[chosen],
            target.points,
            target.normals,
            starts,
            max_corr_dist=cfg.refine_max_corr_voxels * voxel,
            fitness_dist=cfg.fitness_distance_voxels * voxel,
            max_iters=cfg.refine_start_iters,
            target_tree=target.tree,
            source_normals=normals[chosen] if cfg.refine_objective == 'symmetric' else None,
            step_damping=cfg.refine_step_damping,
        )
        fitness = 0.5 * (fitness + self._reverse_fitness(source, target, moved))
        ranked = [
            int(i) for i in np.lexsort((rmse, -fitness)) if rigidity_error(moved[i]) <= RIGID_TOL
        ]
        return moved, fitness, ranked

    def features(
        self, cloud: PreparedCloud, radius_m: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """FPFH descriptors of a prepared cloud at ``radius_m``, computed once per cloud and
        radius (a sequence reuses a frame's as source and as target).

        They are computed on a fixed random subset of at most ``refine_features_max_points``
        dense points (neighbourhoods within the subset), which bounds the time on large frames.

        Returns:
            ``(points (F, 3), features (F, 33), valid (F,) bool)``: the subset and its
            descriptors, see :func:`ropnet_core.global_registration.fpfh_features`.
        """
        cfg = self.config
        key = (
            'fpfh',
            float(radius_m),
            cfg.refine_features_max_neighbors,
            cfg.refine_features_max_points,
            cfg.seed,
        )
        if key not in cloud.cache:
            subset = _fixed_subset(cloud.num_dense, cfg.refine_features_max_points, cfg.seed + 4)
            points = cloud.points[subset]
            features, valid = fpfh_features(
                points,
                cloud.normals[subset],
                radius_m,
                cfg.refine_features_max_neighbors,
                cloud.tree if isinstance(subset, slice) else None,
            )
            cloud.cache[key] = (points, features, valid)
        return cloud.cache[key]

    def feature_candidates(self, source: PreparedCloud, target: PreparedCloud) -> np.ndarray:
        """FGR on FPFH matches of the two clouds, once per radius of
        ``refine_features_radii_voxels`` and matching mode of ``refine_features_matches``.

        Returns:
            (H, 4, 4) rigid estimates of ``T_target_source``; H may be 0 (too few matches, or
            no rotation came out).
        """
        cfg = self.config
        voxel = max(source.voxel_size_m, target.voxel_size_m)
        estimates = []
        for radius_voxels in cfg.refine_features_radii_voxels:
            radius = radius_voxels * voxel  # one radius for both: comparable descriptors
            source_points, source_features, source_valid = self.features(source, radius)
            target_points, target_features, target_valid = self.features(target, radius)
            nearest, mutual = descriptor_matches(
                source_features,
                target_features,
                source_valid=source_valid,
                target_valid=target_valid,
            )
            for mode in cfg.refine_features_matches:
                matches = tuple_test(
                    nearest[mutual] if mode == 'mutual' else nearest,
                    source_points,
                    target_points,
                    rng=np.random.default_rng(cfg.seed + 3),
                )
                if len(matches) < 3:
                    continue
                T = fast_global_registration(
                    source_points,
                    target_points,
                    matches,
                    max_corr_dist=cfg.refine_features_corr_voxels * voxel,
                )
                if np.isfinite(T).all() and rigidity_error(T) <= RIGID_TOL:
                    estimates.append(project_to_rotation(T))
        return np.array(estimates).reshape(-1, 4, 4)

    def _best_distinct(
        self,
        source: PreparedCloud,
        target: PreparedCloud,
        icp_source: np.ndarray,
        estimates: np.ndarray,
        count: int,
        min_angle_deg: float,
        apart_from: np.ndarray | None = None,
    ) -> np.ndarray:
        """Up to ``count`` of the (H, 4, 4) ``estimates`` that explain most of the pair as they
        are (no ICP), each at least ``min_angle_deg`` from those chosen before it and from
        ``apart_from`` when given. Returns (C, 4, 4), best first."""
        dist = self.config.fitness_distance_voxels * max(source.voxel_size_m, target.voxel_size_m)
        as_they_are = [
            self._pair_fitness(
                source, target, E, alignment_quality(icp_source, target.tree, E, dist)[0]
            )
            for E in estimates
        ]
        chosen: list[np.ndarray] = []
        for index in np.argsort(as_they_are)[::-1]:
            others = chosen if apart_from is None else [apart_from, *chosen]
            if len(chosen) < count and all(
                _rotation_angle_deg(estimates[index], other) >= min_angle_deg for other in others
            ):
                chosen.append(estimates[index])
        return np.array(chosen).reshape(-1, 4, 4)

    def _pair_fitness(
        self, source: PreparedCloud, target: PreparedCloud, T: np.ndarray, fitness: float
    ) -> float:
        """Mean of ``fitness`` (the source's on the target at ``T``) and the target's on the
        source (:meth:`_reverse_fitness`)."""
        return 0.5 * (fitness + float(self._reverse_fitness(source, target, T[None])[0]))

    def _reverse_fitness(
        self, source: PreparedCloud, target: PreparedCloud, T: np.ndarray
    ) -> np.ndarray:
        """(H,) fraction of ``refine_start_points`` fixed target points within the inlier
        distance of the source moved by each of the (H, 4, 4) ``T``."""
        cfg = self.config
        dist = cfg.fitness_distance_voxels * max(source.voxel_size_m, target.voxel_size_m)
        points = target.points[
            _fixed_subset(target.num_dense, cfg.refine_start_points, cfg.seed + 2)
        ]
        # Into the source frame: R^T (q - t) for every point, i.e. the row vectors (q - t) R.
        back = (points[None] - T[:, None, :3, 3]) @ T[:, :3, :3]
        found, _ = source.tree.query(
            back.reshape(-1, 3),
            k=1,
            distance_upper_bound=dist,
            workers=query_workers(back.shape[0] * back.shape[1]),
        )
        return (found.reshape(T.shape[0], -1) <= dist).mean(axis=1)

    def _icp_subset(self, source: PreparedCloud) -> np.ndarray | slice:
        """(S,) indices of a fixed random subset of the dense source (``refine_max_points``)."""
        return _fixed_subset(source.num_dense, self.config.refine_max_points, self.config.seed)
