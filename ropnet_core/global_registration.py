"""Feature-based global registration: FPFH descriptors and Fast Global Registration.

The Registrar's candidate that does not depend on the network's estimate. Where ICP from the
network's estimate and the extra starts around it leave much of the pair unexplained, the
right basin is often simply out of their reach (the network is 10-40 deg off); matches of local
surface descriptors are indifferent to how far the source is turned, so they reach it.

- :func:`fpfh_features`: Fast Point Feature Histograms (Rusu, Blodow and Beetz, ICRA 2009):
  for each point, histograms (11 bins each) of the three angles of the Darboux frame between
  it and every neighbour within a radius (SPFH), plus the neighbours' SPFH weighted by inverse
  distance.
- :func:`feature_matches`: nearest neighbours in descriptor space both ways
  (:func:`descriptor_matches`; all of them or only the mutual ones), filtered by the tuple
  test of FGR (:func:`tuple_test`: three matches whose point distances agree in both clouds).
- :func:`fast_global_registration`: Zhou, Park and Koltun, "Fast Global Registration" (ECCV
  2016): a Geman-McClure robust objective over the matches, minimised by Gauss-Newton steps on
  the line process with graduated non-convexity (the kernel scale shrinks from the clouds'
  size to ``max_corr_dist``).

Everything is vectorised numpy / scipy (k-d trees, sparse products); no loop over points.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from ropnet_core.errors import InputError
from ropnet_core.preprocess import query_workers
from ropnet_core.refine import rotation_from_vector

__all__ = [
    'FPFH_BINS',
    'descriptor_matches',
    'fast_global_registration',
    'feature_matches',
    'fpfh_features',
    'tuple_test',
]

FPFH_BINS = 11
"""Bins per angle; a descriptor has 3 * FPFH_BINS values."""


def _histogram_index(value: np.ndarray, low: float, high: float) -> np.ndarray:
    """Bin in [0, FPFH_BINS) of each value of [low, high]."""
    scaled = np.floor((value - low) / (high - low) * FPFH_BINS)
    return np.clip(scaled, 0, FPFH_BINS - 1).astype(np.int64)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) dot products of (3, P) component arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, P) cross products of (3, P) component arrays."""
    return np.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _neighbour_pairs(
    points: np.ndarray, radius: float, max_neighbors: int, tree: cKDTree | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ordered pairs (i, j) of distinct points within ``radius``: i (P,), j (P,), |p_i - p_j|."""
    n = points.shape[0]
    tree = cKDTree(points) if tree is None else tree
    k = min(max_neighbors + 1, n)
    dist, idx = tree.query(points, k=k, distance_upper_bound=radius, workers=query_workers(n))
    dist, idx = dist.reshape(n, k), idx.reshape(n, k)
    rows = np.broadcast_to(np.arange(n)[:, None], idx.shape)
    pair = (idx < n) & (idx != rows) & (dist > 0)
    return rows[pair], idx[pair], dist[pair]


def _pair_features(
    points: np.ndarray, normals: np.ndarray, i: np.ndarray, j: np.ndarray, d_ij: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(alpha, phi, theta) (P,) each of the pairs' Darboux frames, and which pairs have one."""
    # The source of each pair is chosen by the smaller normal-to-line angle.
    # Component arrays (3, P): the cross and dot products are a few vector operations each.
    # Gathered from (3, N) copies, so every component row is contiguous.
    points_t, normals_t = np.ascontiguousarray(points.T), np.ascontiguousarray(normals.T)
    line = (points_t[:, j] - points_t[:, i]) / d_ij
    n_i, n_j = normals_t[:, i], normals_t[:, j]
    swap = _dot(n_i, line) < _dot(n_j, line)
    u = np.where(swap, n_j, n_i)
    n_t = np.where(swap, n_i, n_j)
    d = line * np.where(swap, -1.0, 1.0)
    v = _cross(u, d)
    v_norm = np.sqrt(_dot(v, v))
    usable = v_norm > 1e-9  # a normal along the line has no frame
    v /= np.maximum(v_norm, 1e-9)
    w = _cross(u, v)
    alpha = _dot(v, n_t)
    phi = _dot(u, d)
    theta = np.arctan2(_dot(w, n_t), _dot(u, n_t))
    # Opposite normals (two faces of a thin wall) give theta = +-pi with a sign left to
    # rounding: one bin for both, so the histogram does not depend on it.
    theta[theta < -np.pi + 1e-6] = np.pi
    return alpha, phi, theta, usable


def _spfh(
    i: np.ndarray, alpha: np.ndarray, phi: np.ndarray, theta: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """SPFH (n, 33) of each point from its pairs' features (each histogram sums to 1), and the
    number of pairs of each point (n,)."""
    bins = 3 * FPFH_BINS
    columns = np.stack(
        [
            _histogram_index(alpha, -1.0, 1.0),
            FPFH_BINS + _histogram_index(phi, -1.0, 1.0),
            2 * FPFH_BINS + _histogram_index(theta, -np.pi, np.pi),
        ],
        1,
    )
    spfh = (
        np.bincount((i[:, None] * bins + columns).ravel(), minlength=n * bins)
        .astype(np.float64)
        .reshape(n, bins)
    )
    count = np.bincount(i, minlength=n).astype(np.float64)
    spfh /= np.maximum(count, 1.0)[:, None]
    return spfh, count


def fpfh_features(
    points: np.ndarray,
    normals: np.ndarray,
    radius: float,
    max_neighbors: int,
    tree: cKDTree | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """FPFH descriptors of every point.

    For a point p_i and a neighbour p_j (within ``radius``, at most ``max_neighbors`` nearest),
    the source s of the pair is the one whose normal makes the smaller angle with the line
    between them (so the features do not depend on the order of the pair); with d the unit
    vector from source to target point, u = n_s, v = u x d (normalised), w = u x v, the features
    are alpha = v . n_t, phi = u . d and theta = atan2(w . n_t, u . n_t). SPFH(i) is the
    three histograms of i's pairs, each normalised to sum 1. FPFH(i) = SPFH(i) + the mean of
    SPFH(j) / w_ij over i's neighbours, with w_ij = |p_i - p_j| / radius (unit-free), and each
    of the three histograms is normalised again to sum 1.

    Args:
        points: (N, 3) float points.
        normals: (N, 3) unit normals.
        radius: neighbourhood radius (unit of the points), > 0.
        max_neighbors: most neighbours per point, >= 1.
        tree: k-d tree over ``points`` (built here when None).

    Returns:
        ``(features (N, 33) float64, valid (N,) bool)``; a point without neighbours (or whose
        pairs are all degenerate) has zero features and ``valid`` False.

    Raises:
        InputError: inconsistent shapes or a non-positive radius / neighbour count.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
        raise InputError(
            f'points and normals must both be (N, 3), got {points.shape} and {normals.shape}'
        )
    if not radius > 0 or max_neighbors < 1:
        raise InputError(
            f'radius must be > 0 and max_neighbors >= 1, got {radius} and {max_neighbors}'
        )
    n = points.shape[0]
    bins = 3 * FPFH_BINS
    if n == 0:
        return np.zeros((0, bins)), np.zeros(0, dtype=bool)
    i, j, d_ij = _neighbour_pairs(points, radius, max_neighbors, tree)
    alpha, phi, theta, usable = _pair_features(points, normals, i, j, d_ij)
    i, j, d_ij = i[usable], j[usable], d_ij[usable]
    spfh, count = _spfh(i, alpha[usable], phi[usable], theta[usable], n)
    valid = count > 0
    # FPFH: own SPFH plus the inverse-distance-weighted mean of the neighbours'.
    weight = 1.0 / (np.maximum(d_ij / radius, 1e-6) * np.maximum(count[i], 1.0))
    neighbours = sparse.csr_matrix((weight, (i, j)), shape=(n, n))
    features = spfh + neighbours @ spfh
    blocks = features.reshape(n, 3, FPFH_BINS)
    totals = blocks.sum(axis=2, keepdims=True)
    features = (blocks / np.where(totals > 0, totals, 1.0)).reshape(n, bins)
    features[~valid] = 0.0
    return features, valid


def descriptor_matches(
    source_features: np.ndarray,
    target_features: np.ndarray,
    *,
    source_valid: np.ndarray | None = None,
    target_valid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest descriptors both ways: each source point's nearest target descriptor and each
    target point's nearest source descriptor.

    Args:
        source_features: (N, F) descriptors.
        target_features: (M, F) descriptors.
        source_valid, target_valid: (N,), (M,) bool, points that may be matched (all when None).

    Returns:
        ``(matches (C, 2) int64, mutual (C,) bool)``: the union of both directions as
        (source index, target index) pairs, sorted, and which pairs are each other's nearest.
    """
    src_ids = np.flatnonzero(
        np.ones(len(source_features), bool) if source_valid is None else source_valid
    )
    tgt_ids = np.flatnonzero(
        np.ones(len(target_features), bool) if target_valid is None else target_valid
    )
    if len(src_ids) == 0 or len(tgt_ids) == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=bool)
    forward, backward = _nearest_both_ways(source_features[src_ids], target_features[tgt_ids])
    matches = np.unique(
        np.concatenate(
            [np.stack([src_ids, tgt_ids[forward]], 1), np.stack([src_ids[backward], tgt_ids], 1)]
        ),
        axis=0,
    )
    # A pair is mutual when it is in both directions: its source's forward match is its
    # target and its target's backward match is its source.
    source_pos = np.searchsorted(src_ids, matches[:, 0])
    target_pos = np.searchsorted(tgt_ids, matches[:, 1])
    mutual = (forward[source_pos] == target_pos) & (backward[target_pos] == source_pos)
    return matches.astype(np.int64), mutual


def tuple_test(
    matches: np.ndarray,
    source_points: np.ndarray,
    target_points: np.ndarray,
    *,
    tuple_scale: float = 0.9,
    max_tuples: int = 1000,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """FGR's tuple test: the matches of random triples whose three point distances agree.

    Args:
        matches: (C, 2) int (source index, target index).
        source_points: (N, 3); target_points: (M, 3).
        tuple_scale: a triple passes when each of its three distances in the source is within
            this ratio of the same distance in the target.
        max_tuples: stop after this many passing triples (at most 100 draws per match).
        rng: random generator of the triples (a fixed seed when None, so results repeat).

    Returns:
        (C', 2) the matches of the passing triples; ``matches`` itself when none passed or
        there are fewer than three.
    """
    matches = np.asarray(matches, dtype=np.int64)
    if len(matches) < 3:
        return matches
    rng = np.random.default_rng(0) if rng is None else rng
    p_all, q_all = source_points[matches[:, 0]], target_points[matches[:, 1]]
    scale2 = tuple_scale**2
    passing: list[np.ndarray] = []
    found = 0
    # Draw in chunks until ``max_tuples`` passed or 100 draws per match were made.
    chunk = 10 * len(matches)
    for _ in range(10):
        draws = rng.integers(0, len(matches), size=(chunk, 3))
        for a, b in ((0, 1), (1, 2), (2, 0)):  # each edge on the draws still passing
            dp = ((p_all[draws[:, a]] - p_all[draws[:, b]]) ** 2).sum(axis=1)
            dq = ((q_all[draws[:, a]] - q_all[draws[:, b]]) ** 2).sum(axis=1)
            draws = draws[(dp > 0) & (dq > 0) & (dp * scale2 < dq) & (dq * scale2 < dp)]
        passing.append(draws)
        found += len(draws)
        if found >= max_tuples:
            break
    kept = np.concatenate(passing)[:max_tuples]
    if len(kept) == 0:
        return matches
    return matches[np.unique(kept.ravel())]


def feature_matches(
    source_features: np.ndarray,
    target_features: np.ndarray,
    source_points: np.ndarray,
    target_points: np.ndarray,
    *,
    source_valid: np.ndarray | None = None,
    target_valid: np.ndarray | None = None,
    mutual: bool = False,
    tuple_scale: float = 0.9,
    max_tuples: int = 1000,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Putative correspondences: :func:`descriptor_matches` (all of them, or with ``mutual``
    only the mutual ones), then :func:`tuple_test`.

    Args:
        source_features: (N, F) descriptors of ``source_points`` (N, 3).
        target_features: (M, F) descriptors of ``target_points`` (M, 3).
        source_valid, target_valid: (N,), (M,) bool, points that may be matched (all when None).
        mutual: keep only mutual nearest descriptors.
        tuple_scale, max_tuples, rng: see :func:`tuple_test`.

    Returns:
        (C, 2) int64 pairs (source index, target index).
    """
    matches, is_mutual = descriptor_matches(
        source_features, target_features, source_valid=source_valid, target_valid=target_valid
    )
    if mutual:
        matches = matches[is_mutual]
    return tuple_test(
        matches,
        source_points,
        target_points,
        tuple_scale=tuple_scale,
        max_tuples=max_tuples,
        rng=rng,
    )


def _nearest_both_ways(
    a: np.ndarray, b: np.ndarray, block: int = 1024
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest row of ``b`` (M, F) for each row of ``a`` (N, F) and of ``a`` for each of ``b``.

    Brute force in blocks of ``block`` rows of ``a``: in descriptor dimensions (33) a k-d tree
    is no faster than one matrix product, and this is half the work of two tree queries.

    Returns:
        ``(forward (N,), backward (M,))`` int64 indices.
    """
    b_norm = (b * b).sum(axis=1)
    forward = np.empty(len(a), dtype=np.int64)
    best = np.full(len(b), np.inf)
    backward = np.zeros(len(b), dtype=np.int64)
    for start in range(0, len(a), block):
        rows = a[start : start + block]
        # |a|^2 is constant along a row and does not change its argmin; it does the columns'.
        d2 = (rows * rows).sum(axis=1)[:, None] - 2.0 * rows @ b.T + b_norm[None]
        forward[start : start + len(rows)] = d2.argmin(axis=1)
        column = d2.argmin(axis=0)
        column_best = d2[column, np.arange(len(b))]
        better = column_best < best
        best[better] = column_best[better]
        backward[better] = column[better] + start
    return forward, backward


def _geman_mcclure_step(moved: np.ndarray, q: np.ndarray, mu: float) -> np.ndarray:
    """Small step x = (omega, tau) (6,) of the line-process weighted least squares.

    Args:
        moved: (C, 3) matched source points at the current estimate.
        q: (C, 3) their target points.
        mu: the Geman-McClure kernel scale (squared unit of the points).
    """
    residual = moved - q  # (C, 3)
    weight = (mu / (mu + np.einsum('ij,ij->i', residual, residual))) ** 2
    # The residual after a small step x = (omega, tau) is residual + J x with
    # J = [-[moved]_x, I]; the normal equations J^T W J x = -J^T W residual, summed in
    # closed form: [[sum w (|m|^2 I - m m^T), sum w [m]_x], [-sum w [m]_x, sum w I]] x =
    # -[sum w m x r, sum w r].
    wm = moved * weight[:, None]
    total, centre = weight.sum(), wm.sum(axis=0)
    second = wm.T @ moved  # sum w m m^T
    cx = np.array(
        [
            [0.0, -centre[2], centre[1]],
            [centre[2], 0.0, -centre[0]],
            [-centre[1], centre[0], 0.0],
        ]
    )
    A = np.empty((6, 6))
    A[:3, :3] = np.trace(second) * np.eye(3) - second
    A[:3, 3:] = cx
    A[3:, :3] = -cx
    A[3:, 3:] = total * np.eye(3)
    b = np.concatenate([np.cross(wm, residual).sum(axis=0), weight @ residual])
    x = -np.linalg.solve(A + (1e-12 * np.trace(A) + 1e-300) * np.eye(6), b)
    return x


def fast_global_registration(
    source_points: np.ndarray,
    target_points: np.ndarray,
    matches: np.ndarray,
    *,
    max_corr_dist: float,
    iterations: int = 64,
    decrease_every: int = 4,
    division_factor: float = 2.0,
) -> np.ndarray:
    """Fast Global Registration of matched points (Zhou, Park and Koltun, ECCV 2016).

    Minimises sum_k mu * r_k^2 / (mu + r_k^2) over the matches (r_k = |q_k - T p_k|, the
    Geman-McClure kernel) through its line process: each Gauss-Newton step weighs match k by
    (mu / (mu + r_k^2))^2. ``mu`` starts at the squared diameter of the target and is divided
    by ``division_factor`` every ``decrease_every`` steps while it stays above
    ``max_corr_dist``^2 (graduated non-convexity: wide first, then only the consistent matches
    count). Both clouds are centred first, so the small-angle steps turn about their middle.

    Args:
        source_points: (N, 3) points.
        target_points: (M, 3) points.
        matches: (C, 2) int (source index, target index), e.g. :func:`feature_matches`.
        max_corr_dist: the final kernel scale (unit of the points), > 0.
        iterations: Gauss-Newton steps.
        decrease_every: steps between reductions of ``mu``.
        division_factor: how much each reduction divides ``mu`` by, > 1.

    Returns:
        (4, 4) float64 rigid ``T_target_source``; the identity when there are fewer than three
        matches.

    Raises:
        InputError: bad shapes or parameters.
    """
    matches = np.asarray(matches)
    if matches.ndim != 2 or matches.shape[1] != 2:
        raise InputError(f'matches must be (C, 2), got shape {matches.shape}')
    if not max_corr_dist > 0 or not division_factor > 1 or decrease_every < 1:
        raise InputError('max_corr_dist must be > 0, division_factor > 1 and decrease_every >= 1')
    if len(matches) < 3:
        return np.eye(4)
    p = np.asarray(source_points, dtype=np.float64)[matches[:, 0]]
    q = np.asarray(target_points, dtype=np.float64)[matches[:, 1]]
    source_centre = np.asarray(source_points, dtype=np.float64).mean(axis=0)
    target_centre = np.asarray(target_points, dtype=np.float64).mean(axis=0)
    p, q = p - source_centre, q - target_centre
    extent = np.asarray(target_points, dtype=np.float64) - target_centre
    mu = max(float(4.0 * (extent * extent).sum(axis=1).max()), max_corr_dist**2)
    R, t = np.eye(3), np.zeros(3)
    for step in range(iterations):
        if step and step % decrease_every == 0 and mu > max_corr_dist**2:
            mu = max(mu / division_factor, max_corr_dist**2)
        x = _geman_mcclure_step(p @ R.T + t, q, mu)
        dR = rotation_from_vector(x[:3])
        R, t = dR @ R, dR @ t + x[3:]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t + target_centre - R @ source_centre
    return T
