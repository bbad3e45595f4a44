"""The Registration's information matrix: ICP's normalised matrix in the metric twist."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from scipy.spatial import cKDTree

from ropnet_core.refine import point_to_plane_information
from ropnet_core.registration.registrar import _metric_information


def test_metric_information_is_j_t_w_j_of_the_twist_at_the_target_origin() -> None:
    rng = np.random.default_rng(0)
    # A box corner far from the origin: three planes, offset so the centre matters.
    n = 400
    planes = [
        np.c_[rng.uniform(0, 2, n), rng.uniform(0, 2, n), np.zeros(n)],
        np.c_[np.zeros(n), rng.uniform(0, 2, n), rng.uniform(0, 2, n)],
        np.c_[rng.uniform(0, 2, n), np.zeros(n), rng.uniform(0, 2, n)],
    ]
    normals = np.repeat(np.eye(3)[[2, 0, 1]], n, axis=0)
    target = np.vstack(planes) + np.array([5.0, -3.0, 2.0])
    source = target + rng.normal(0.0, 0.004, target.shape)
    T = np.eye(4)
    gate, voxel = 0.05, 0.01
    pair = SimpleNamespace(
        config=SimpleNamespace(refine=SimpleNamespace(final_corr_voxels=gate / voxel)),
        voxel_m=voxel,
        icp_source=source,
        target=SimpleNamespace(points=target, normals=normals, tree=cKDTree(target)),
    )
    normalised = point_to_plane_information(source, target, normals, T, max_corr_dist=gate)
    metric = _metric_information(pair, T, normalised)
    # Direct: r = n . (p + v + w x p - q): dr/dv = n, dr/dw = p x n; Huber weights.
    dist, idx = pair.target.tree.query(source, distance_upper_bound=gate)
    keep = dist <= gate
    p, nn = source[keep], normals[idx[keep]]
    r = np.abs(np.einsum('ij,ij->i', p - target[idx[keep]], nn))
    w = np.where(r <= gate / 3, 1.0, gate / 3 / r)
    J = np.c_[nn, np.cross(p, nn)]
    np.testing.assert_allclose(metric, (J * w[:, None]).T @ J, rtol=1e-9, atol=1e-6)
    assert not _metric_information(pair, T, np.zeros((6, 6))).any()
