"""Scan preprocessing for the registrar: clean, crop, voxelise, estimate normals, sample.

A raw frame (depth camera or LiDAR, 10^4-10^6 points in metres) becomes a :class:`PreparedCloud`:

1. drop rows with NaN/Inf, optionally crop by range from the sensor (the cloud's origin);
2. voxel downsample (mean of the points in each voxel) into the *dense* cloud used by ICP; the
   voxel size is given in metres or derived from the cloud's robust extent;
3. normals: kept from the input when it has them (voxel-averaged), else PCA over the k nearest
   dense neighbours, oriented towards the sensor or away from the centroid;
4. the network sample: ``num_points`` dense points by farthest-point or random sampling.

The pair normalisation (:func:`pair_similarity`) maps both clouds of a pair with ONE similarity
``x_n = s (x - c)`` into the unit sphere the network was trained in; :func:`similarity_to_metric`
brings a transform estimated there back exactly: ``T = S^-1 T_n S``, so the rotation is unchanged
and the translation is ``t_n / s + c - R c``.

Everything here is numpy/scipy, vectorised over points (FPS loops over its picks only).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ropnet_core.errors import InputError
from ropnet_core.voxels import VoxelGrid, auto_voxel_size, voxel_downsample

__all__ = [
    'ORIENTATIONS',
    'SAMPLINGS',
    'PreparedCloud',
    'VoxelGrid',
    'as_cloud',
    'auto_voxel_size',
    'estimate_normals',
    'farthest_point_sample',
    'finite_rows',
    'pair_similarity',
    'prepare_cloud',
    'query_workers',
    'range_mask',
    'similarity_to_metric',
    'voxel_downsample',
]

SAMPLINGS = ('fps', 'random')
"""How the network sample is drawn from the dense cloud."""
ORIENTATIONS = ('sensor', 'outward')
"""Normal orientation: towards the sensor at the cloud's origin, or away from its centroid."""

_COLLINEAR_RATIO = 1e-6
"""A cloud whose second covariance eigenvalue is below this fraction of the first is a line."""
_MAX_VOXEL_ROUNDS = 6
_PARALLEL_QUERY_POINTS = 5000
"""k-d tree queries of fewer points run on one thread: starting workers costs more."""


@dataclass(frozen=True, eq=False)
class PreparedCloud:
    """One frame, preprocessed once and reusable as source and as target.

    Attributes:
        points: (D, 3) float64 dense downsampled cloud (m), the one ICP aligns.
        normals: (D, 3) float64 unit normals of ``points``.
        tree: k-d tree over ``points``.
        sample_idx: (K,) int64 indices into ``points`` of the network sample,
            K = min(num_points, D).
        input_to_dense: (N_input,) int64 dense point of each input point; -1 for points dropped
            as non-finite or out of range.
        dense_to_input: (D,) int64 one input point represented by each dense point.
        dense_to_sample: (D,) int64 nearest network-sample point (position in ``sample_idx``)
            of each dense point, used to interpolate overlap scores.
        voxel_size_m: voxel edge actually used (m).
        num_input: rows of the input cloud.
        timings_s: seconds spent per stage: ``clean``, ``voxel``, ``normals``, ``sample``,
            ``total``.
        cache: data derived from the cloud on demand and kept with it (e.g. the Registrar's
            FPFH descriptors), keyed by what it depends on; a copy made with
            ``dataclasses.replace`` starts with an empty one.
    """

    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree
    sample_idx: np.ndarray
    input_to_dense: np.ndarray
    dense_to_input: np.ndarray
    dense_to_sample: np.ndarray
    voxel_size_m: float
    num_input: int
    timings_s: dict[str, float] = field(default_factory=dict)
    cache: dict[tuple, object] = field(default_factory=dict, init=False, repr=False)

    @property
    def num_dense(self) -> int:
        """D, the number of dense points."""
        return int(self.points.shape[0])

    @property
    def sample(self) -> np.ndarray:
        """(K, 6) float64 network sample: xyz (m) and unit normals."""
        return np.concatenate([self.points[self.sample_idx], self.normals[self.sample_idx]], 1)

    def input_values(self, sample_values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Spread per-sample values to every input point (nearest sample point, via its voxel).

        Args:
            sample_values: (K,) values on the network sample.
            fill: value of dropped input points.

        Returns:
            (N_input,) values, ``fill`` where the input point was dropped.
        """
        sample_values = np.asarray(sample_values)
        if sample_values.shape != self.sample_idx.shape:
            raise InputError(
                f'expected {self.sample_idx.shape[0]} sample values, got '
                f'shape {sample_values.shape}'
            )
        per_dense = sample_values[self.dense_to_sample]
        out = np.full(self.num_input, fill, dtype=sample_values.dtype)
        kept = self.input_to_dense >= 0
        out[kept] = per_dense[self.input_to_dense[kept]]
        return out


def as_cloud(cloud: object) -> np.ndarray:
    """Check that ``cloud`` is an (N, 3) or (N, 6) real array and return it as a numpy array.

    Raises:
        InputError: not array-like, not real-valued, or of another shape (e.g. (N, 4)).
    """
    try:
        array = np.asarray(cloud)
    except (TypeError, ValueError) as err:
        raise InputError(f'cloud is not an array: {err}') from err
    if array.dtype.kind not in 'fiu':
        raise InputError(f'cloud must hold real numbers, got dtype {array.dtype}')
    if array.ndim != 2 or array.shape[1] not in (3, 6):
        raise InputError(
            f'cloud must have shape (N, 3) (xyz) or (N, 6) (xyz + normals), got {array.shape}'
        )
    return array


def query_workers(num_queries: int) -> int:
    """``workers`` argument of ``cKDTree.query`` for ``num_queries`` query points."""
    return 1 if num_queries < _PARALLEL_QUERY_POINTS else -1


def finite_rows(cloud: np.ndarray) -> np.ndarray:
    """(N,) bool, True where every value of the row is finite.

    A float64 sum of the columns is NaN or Inf exactly when some value is (float32 values cannot
    overflow it); column by column it costs a few vector adds instead of an (N, C) mask.
    """
    if cloud.dtype.kind in 'iu':
        return np.ones(cloud.shape[0], dtype=bool)
    total = cloud[:, 0].astype(np.float64)
    for column in range(1, cloud.shape[1]):
        total += cloud[:, column]
    return np.isfinite(total)


def range_mask(xyz: np.ndarray, min_range_m: float, max_range_m: float) -> np.ndarray:
    """(N,) bool, True where ``min_range_m <= |p| <= max_range_m`` (0 switches a bound off).

    Args:
        xyz: (N, 3) points in the sensor frame (m).
        min_range_m: smallest kept distance from the origin (m).
        max_range_m: largest kept distance (m); 0 = no upper bound.
    """
    sq = np.einsum('ij,ij->i', xyz, xyz)
    keep = sq >= min_range_m * min_range_m
    if max_range_m > 0:
        keep &= sq <= max_range_m * max_range_m
    return keep


def estimate_normals(
    points: np.ndarray,
    tree: cKDTree,
    k: int,
    orient: str = 'sensor',
    subset: np.ndarray | None = None,
) -> np.ndarray:
    """Unit normals by PCA over the k nearest neighbours (smallest covariance eigenvector).

    Args:
        points: (D, 3) points (m).
        tree: k-d tree over ``points``.
        k: neighbours per point including itself (clamped to D), >= 3.
        orient: ``'sensor'`` turns normals towards the origin (the sensor of a scan),
            ``'outward'`` away from the centroid (object-like clouds).
        subset: (S,) indices of the points whose normals are wanted; None = all.

    Returns:
        (S, 3) or (D, 3) float64 unit normals.
    """
    if orient not in ORIENTATIONS:
        raise InputError(f'orient must be one of {ORIENTATIONS}, got {orient!r}')
    query = points if subset is None else points[subset]
    k = min(int(k), points.shape[0])
    if k < 3:
        raise InputError(f'normals need at least 3 neighbours, got k={k}')
    _, nbr = tree.query(query, k=k, workers=query_workers(query.shape[0]))
    # Coordinate-major (3, S, k) neighbourhoods: the six covariance entries are plain
    # multiply-and-sum passes, much faster than a batched (3, k) @ (k, 3) matmul.
    local = points.T[:, nbr]
    local -= local.mean(axis=2, keepdims=True)
    cov = np.empty((query.shape[0], 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.einsum('ij,ij->i', local[a], local[b])
    _, vectors = np.linalg.eigh(cov)
    normals = vectors[:, :, 0]
    towards = -query if orient == 'sensor' else query - points.mean(axis=0)
    flip = np.einsum('ij,ij->i', normals, towards) < 0
    normals[flip] *= -1.0
    return normals


def farthest_point_sample(points: np.ndarray, m: int) -> np.ndarray:
    """Greedy farthest-point sampling from index 0 (ties: lowest index).

    Args:
        points: (D, 3) points.
        m: picks, 1 <= m <= D.

    Returns:
        (m,) int64 distinct indices into ``points``.
    """
    n = points.shape[0]
    if not 1 <= m <= n:
        raise InputError(f'm must be in [1, {n}], got {m}')
    # Contiguous coordinate columns and preallocated buffers: each pick is 8 vector ops.
    x, y, z = (np.ascontiguousarray(points[:, i]) for i in range(3))
    min_sq = np.full(n, np.inf)
    sq = np.empty(n)
    tmp = np.empty(n)
    picked = np.empty(m, dtype=np.int64)
    current = 0
    for j in range(m):
        picked[j] = current
        np.subtract(x, x[current], out=sq)
        np.multiply(sq, sq, out=sq)
        np.subtract(y, y[current], out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        np.add(sq, tmp, out=sq)
        np.subtract(z, z[current], out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        np.add(sq, tmp, out=sq)
        np.minimum(min_sq, sq, out=min_sq)
        current = int(min_sq.argmax())
    return picked


def _clean(
    array: np.ndarray, min_range_m: float, max_range_m: float, min_points: int
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Finite rows in range: xyz (K, 3) float64, their normals (K, 3) or None, indices (K,)."""
    num_input = array.shape[0]
    xyz = array[:, :3].astype(np.float64)
    keep = finite_rows(array)
    if min_range_m > 0 or max_range_m > 0:
        # Non-finite rows compare False, and they are dropped by ``keep`` anyway.
        with np.errstate(invalid='ignore', over='ignore'):
            keep &= range_mask(xyz, min_range_m, max_range_m)
    kept_idx = np.flatnonzero(keep)
    if kept_idx.shape[0] < min_points:
        raise InputError(
            f'too few usable points: {kept_idx.shape[0]} of {num_input} are finite '
            f'and in range, need at least {min_points}'
        )
    if kept_idx.shape[0] < num_input:
        xyz = xyz[kept_idx]
    input_normals = array[kept_idx, 3:].astype(np.float64) if array.shape[1] == 6 else None
    return xyz, input_normals, kept_idx


def _downsample(
    xyz: np.ndarray,
    input_normals: np.ndarray | None,
    voxel_size_m: float | None,
    voxel_auto_fraction: float,
    max_dense_points: int,
    min_points: int,
) -> tuple[VoxelGrid, np.ndarray, np.ndarray, float]:
    """Voxel grid of (K, 3) points; the voxel grows (regrouping voxels) while it holds too many.

    Returns:
        The final grid, the voxel of each point (K,), one point of each voxel (D,) and the
        final voxel edge (m).

    Raises:
        InputError: fewer than ``min_points`` voxels, or collinear voxel centres.
    """
    voxel = float(voxel_size_m) if voxel_size_m else auto_voxel_size(xyz, voxel_auto_fraction)
    grid = voxel_downsample(xyz, voxel, input_normals)
    point_voxel, first_point = grid.point_voxel, grid.first_point
    for _ in range(_MAX_VOXEL_ROUNDS):
        if grid.points.shape[0] <= max_dense_points:
            break
        voxel *= max(1.2, 1.05 * np.sqrt(grid.points.shape[0] / max_dense_points))
        grid = voxel_downsample(grid.points, voxel, grid.normals, grid.counts)
        point_voxel = grid.point_voxel[point_voxel]
        first_point = first_point[grid.first_point]
    num_dense = grid.points.shape[0]
    if num_dense < min_points:
        raise InputError(
            f'too few points after voxel downsampling ({voxel:.4g} m voxels): '
            f'{num_dense}, need at least {min_points}'
        )
    eigenvalues = np.linalg.eigvalsh(np.cov(grid.points.T))
    if eigenvalues[1] <= _COLLINEAR_RATIO * eigenvalues[2]:
        raise InputError(f'the points are collinear (covariance eigenvalues {eigenvalues})')
    return grid, point_voxel, first_point, voxel


def _dense_normals(
    points: np.ndarray,
    tree: cKDTree,
    voxel_normals: np.ndarray | None,
    normal_neighbors: int,
    orient_normals: str,
) -> np.ndarray:
    """(D, 3) unit normals: the input's (voxel-averaged) where they exist, PCA elsewhere."""
    if voxel_normals is None:
        return estimate_normals(points, tree, normal_neighbors, orient_normals)
    # Opposite normals can cancel in a voxel; those voxels get PCA normals.
    length = np.linalg.norm(voxel_normals, axis=1, keepdims=True)
    missing = np.flatnonzero(length[:, 0] < 1e-3)
    normals = voxel_normals / np.maximum(length, 1e-3)
    if missing.size:
        normals[missing] = estimate_normals(
            points, tree, normal_neighbors, orient_normals, subset=missing
        )
    return normals


def _network_sample(
    points: np.ndarray, num_points: int, sampling: str, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """The network sample (K,) of (D, 3) points and the dense -> sample map (D,) (nearest)."""
    num_dense = points.shape[0]
    k = min(num_points, num_dense)
    if sampling == 'fps':
        sample_idx = farthest_point_sample(points, k)
    else:
        sample_idx = np.sort(np.random.default_rng(seed).choice(num_dense, k, replace=False))
    if k == num_dense:
        dense_to_sample = np.argsort(sample_idx)
    else:
        _, dense_to_sample = cKDTree(points[sample_idx]).query(
            points, k=1, workers=query_workers(num_dense)
        )
    return sample_idx, dense_to_sample


class _StageClock:
    """Seconds per preprocessing stage, each timed from the end of the one before."""

    def __init__(self) -> None:
        self.start = self.last = time.perf_counter()
        self.timings: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        """Record the seconds since the previous lap (or the start) as ``stage``."""
        now = time.perf_counter()
        self.timings[stage] = now - self.last
        self.last = now

    def stop(self) -> dict[str, float]:
        """The laps in order, then ``total``: the seconds since the start."""
        self.timings['total'] = time.perf_counter() - self.start
        return self.timings


@dataclass(frozen=True, eq=False)
class _DenseCloud:
    """A frame after the dense stage (clean, voxel grid, normals), before sampling.

    Attributes:
        points: (D, 3) float64 voxel means (m).
        normals: (D, 3) float64 unit normals of ``points``.
        tree: k-d tree over ``points``.
        kept_idx: (K,) int64 input rows that are finite and in range.
        point_voxel: (K,) int64 dense point of each kept row.
        first_point: (D,) int64 one kept row (position in ``kept_idx``) of each dense point.
        voxel_size_m: final voxel edge (m).
        num_input: rows of the input cloud, N_input.
    """

    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree
    kept_idx: np.ndarray
    point_voxel: np.ndarray
    first_point: np.ndarray
    voxel_size_m: float
    num_input: int


def _dense_cloud(
    array: np.ndarray,
    clock: _StageClock,
    *,
    min_range_m: float,
    max_range_m: float,
    voxel_size_m: float | None,
    voxel_auto_fraction: float,
    max_dense_points: int,
    min_points: int,
    normal_neighbors: int,
    orient_normals: str,
) -> _DenseCloud:
    """Clean, voxelise and add normals to an (N, 3) or (N, 6) checked cloud (stages ``clean``,
    ``voxel``, ``normals`` on ``clock``); the options are those of :func:`prepare_cloud`."""
    xyz, input_normals, kept_idx = _clean(array, min_range_m, max_range_m, min_points)
    clock.lap('clean')
    grid, point_voxel, first_point, voxel = _downsample(
        xyz, input_normals, voxel_size_m, voxel_auto_fraction, max_dense_points, min_points
    )
    clock.lap('voxel')
    tree = cKDTree(grid.points)
    normals = _dense_normals(grid.points, tree, grid.normals, normal_neighbors, orient_normals)
    clock.lap('normals')
    return _DenseCloud(
        points=grid.points,
        normals=normals,
        tree=tree,
        kept_idx=kept_idx,
        point_voxel=point_voxel,
        first_point=first_point,
        voxel_size_m=voxel,
        num_input=array.shape[0],
    )


def _sampled_cloud(
    dense: _DenseCloud, num_points: int, sampling: str, seed: int, clock: _StageClock
) -> PreparedCloud:
    """Draw the network sample of ``dense`` (stage ``sample``) and map the input onto it."""
    sample_idx, dense_to_sample = _network_sample(dense.points, num_points, sampling, seed)
    input_to_dense = np.full(dense.num_input, -1, dtype=np.int64)
    input_to_dense[dense.kept_idx] = dense.point_voxel
    clock.lap('sample')
    timings = clock.stop()
    return PreparedCloud(
        points=dense.points,
        normals=dense.normals,
        tree=dense.tree,
        sample_idx=sample_idx,
        input_to_dense=input_to_dense,
        dense_to_input=dense.kept_idx[dense.first_point],
        dense_to_sample=np.asarray(dense_to_sample, dtype=np.int64),
        voxel_size_m=dense.voxel_size_m,
        num_input=dense.num_input,
        timings_s=timings,
    )


def prepare_cloud(
    cloud: object,
    *,
    num_points: int = 717,
    sampling: str = 'random',
    voxel_size_m: float | None = None,
    voxel_auto_fraction: float = 1 / 64,
    max_dense_points: int = 6000,
    min_range_m: float = 0.0,
    max_range_m: float = 0.0,
    normal_neighbors: int = 10,
    orient_normals: str = 'sensor',
    min_points: int = 32,
    seed: int = 0,
) -> PreparedCloud:
    """Preprocess one frame (see the module docstring).

    Args:
        cloud: (N, 3) xyz or (N, 6) xyz + normals (m), any real dtype.
        num_points: size of the network sample.
        sampling: ``'random'`` (uniform over the voxels, like the training pairs) or ``'fps'``
            (farthest point).
        voxel_size_m: voxel edge (m); None or 0 derives it from the extent.
        voxel_auto_fraction: automatic voxel edge as a fraction of the robust diagonal.
        max_dense_points: if the dense cloud is larger, the voxel grows until it is not.
        min_range_m: drop points closer to the sensor (m).
        max_range_m: drop points farther from the sensor (m); 0 = off.
        normal_neighbors: k of the PCA normals.
        orient_normals: ``'sensor'`` or ``'outward'`` (see :func:`estimate_normals`).
        min_points: fewest dense points a usable cloud has.
        seed: seed of random sampling.

    Returns:
        :class:`PreparedCloud`.

    Raises:
        InputError: wrong shape or dtype, or too few usable points (empty, all NaN, all out of
            range, coincident, collinear).
    """
    if sampling not in SAMPLINGS:
        raise InputError(f'sampling must be one of {SAMPLINGS}, got {sampling!r}')
    clock = _StageClock()
    dense = _dense_cloud(
        as_cloud(cloud),
        clock,
        min_range_m=min_range_m,
        max_range_m=max_range_m,
        voxel_size_m=voxel_size_m,
        voxel_auto_fraction=voxel_auto_fraction,
        max_dense_points=max_dense_points,
        min_points=min_points,
        normal_neighbors=normal_neighbors,
        orient_normals=orient_normals,
    )
    return _sampled_cloud(dense, num_points, sampling, seed, clock)


def pair_similarity(source_xyz: np.ndarray, target_xyz: np.ndarray) -> tuple[np.ndarray, float]:
    """One similarity ``x_n = scale * (x - centre)`` that puts both clouds in the unit sphere.

    The centre is the mean of the two centroids; the scale makes the farthest point of either
    cloud land on the unit sphere. Applied to both clouds, it keeps their relative rigid motion
    rigid (see :func:`similarity_to_metric`).

    Args:
        source_xyz: (N, 3) source points (m).
        target_xyz: (M, 3) target points (m).

    Returns:
        ``(centre (3,) float64 m, scale float 1/m)``.

    Raises:
        InputError: the clouds are empty or all their points coincide.
    """
    if source_xyz.shape[0] == 0 or target_xyz.shape[0] == 0:
        raise InputError('pair_similarity needs non-empty clouds')
    centre = 0.5 * (source_xyz.mean(axis=0) + target_xyz.mean(axis=0))
    radius = max(
        float(np.sqrt(np.max(np.sum((source_xyz - centre) ** 2, axis=1)))),
        float(np.sqrt(np.max(np.sum((target_xyz - centre) ** 2, axis=1)))),
    )
    if not radius > 0:
        raise InputError('the points of both clouds coincide; no scale can normalise them')
    return centre, 1.0 / radius


def similarity_to_metric(T_normalised: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    """Bring a rigid transform estimated on normalised clouds back to metres.

    With ``S = [[s I, -s c], [0, 1]]`` applied to both clouds, ``T = S^-1 T_n S``:
    ``R = R_n`` and ``t = t_n / s + c - R_n c``.

    Args:
        T_normalised: (4, 4) transform between the normalised clouds.
        centre: (3,) centre c of the similarity (m).
        scale: its scale s (1/m).

    Returns:
        (4, 4) float64 transform between the original clouds.
    """
    T_n = np.asarray(T_normalised, dtype=np.float64)
    R = T_n[:3, :3]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = T_n[:3, 3] / scale + centre - R @ centre
    return T
