"""Synthetic scans (m) shared by the registration tests: a well-posed room and ill-posed scenes,
plus the error measure those tests use (transforms: ``icp_double.make_transform``).

Imported by the test modules as a plain module (pytest puts ``test/`` on the import path), like
``icp_double``.
"""

from __future__ import annotations

import numpy as np
from icp_double import make_transform as transform

from ropnet_core.config import CGConfig, ModelConfig, TFMRConfig
from ropnet_core.data.procedural import generate_shape

SMALL_MODEL = ModelConfig(
    cg=CGConfig(
        encoder_channels=(16, 32),
        transform_decoder_channels=(32, 7),
        overlap_decoder_channels=(32, 2),
    ),
    tfmr=TFMRConfig(
        num_neighbors=16,
        local_channels=(16, 32),
        attention_channels=32,
        num_attention_blocks=2,
        group_norm_groups=4,
        top_n1=96,
    ),
)
"""A ROPNet small enough for fast tests (random weights; speed and plumbing, not accuracy)."""


def room(num_points: int, seed: int) -> np.ndarray:
    """(N, 3) points on a floor, three walls and two boxes (m), noise 5 mm; not symmetric."""
    rng = np.random.default_rng(seed)
    n = num_points // 6
    parts = [
        np.c_[rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), np.full(n, -1.0)],
        np.c_[np.full(n, 4.0), rng.uniform(-3, 3, n), rng.uniform(-1, 2, n)],
        np.c_[rng.uniform(-4, 4, n), np.full(n, 3.0), rng.uniform(-1, 2, n)],
        np.c_[rng.uniform(-4, 0, n), np.full(n, -3.0), rng.uniform(-1, 2, n)],
        rng.uniform([1.0, -1.0, -1.0], [2.0, 0.5, 0.3], (n, 3)),
        rng.uniform([-2.5, 1.0, -1.0], [-1.8, 2.2, 1.0], (num_points - 5 * n, 3)),
    ]
    return np.vstack(parts) + rng.normal(0, 0.005, (num_points, 3))


def plane(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """A 10 m x 10 m floor: in-plane translation and yaw are unobservable."""
    return np.c_[rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.normal(0, 0.005, n)]


def corridor(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """A 20 m rectangular tube along x (walls at y = +-1, floor 0, ceiling 2.5): travel along it
    is unobservable."""
    k = n // 4
    x = rng.uniform(-10, 10, (4, k))
    points = np.vstack(
        [
            np.c_[x[0], np.full(k, -1.0), rng.uniform(0, 2.5, k)],
            np.c_[x[1], np.full(k, 1.0), rng.uniform(0, 2.5, k)],
            np.c_[x[2], rng.uniform(-1, 1, k), np.zeros(k)],
            np.c_[x[3], rng.uniform(-1, 1, k), np.full(k, 2.5)],
        ]
    )
    return points + rng.normal(0, 0.005, points.shape)


def sphere(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """The inside of a 3 m sphere around the sensor: every rotation about its centre is
    unobservable."""
    directions = rng.normal(size=(n, 3))
    points = 3.0 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    return points + rng.normal(0, 0.005, points.shape)


def errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error) of T against T_gt."""
    E = np.linalg.inv(T_gt) @ T
    angle = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    return float(angle), float(np.linalg.norm(E[:3, 3]))


def partial_noisy_pair(family: str, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A procedural shape seen twice as in the benchmarks: each view keeps the 70 % of the
    points beyond a random plane and gets N(0, 0.01) noise. (source (N, 6), target (M, 6),
    T_target_source)."""
    points, normals = generate_shape(family, seed, 1024)
    rng = np.random.default_rng(seed)
    T_gt = transform((20.0, -15.0, 10.0), (0.2, -0.1, 0.1))

    def view() -> tuple[np.ndarray, np.ndarray]:
        height = points @ rng.normal(size=3)
        keep = height > np.quantile(height, 0.3)
        return points[keep] + rng.normal(0.0, 0.01, (int(keep.sum()), 3)), normals[keep]

    target = np.concatenate(view(), axis=1)
    seen, seen_normals = view()
    source = np.c_[(seen - T_gt[:3, 3]) @ T_gt[:3, :3], seen_normals @ T_gt[:3, :3]]
    return source, target, T_gt
