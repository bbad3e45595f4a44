"""Test doubles of ``ropnet_core.registrar.Registrar``: point-to-point ICP and a scripted one.

Used by the tracker and node tests so they never load the network.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation


@dataclass
class Registration:
    """Same fields as ``ropnet_core.registrar.Registration``."""

    T_target_source: np.ndarray
    overlap_score: np.ndarray
    representative_idx: np.ndarray
    fitness: float
    inlier_rmse: float
    timings_s: dict[str, float] = field(default_factory=dict)
    valid: bool = True
    reason: str = ''


@dataclass
class PreparedCloud:
    """A cloud with its k-d tree, built once."""

    points: np.ndarray
    tree: cKDTree


class IcpRegistrar:
    """Point-to-point ICP from identity (Besl-McKay with SVD), enough for small motions.

    Args:
        max_distance_m: correspondences farther apart are ignored; also the inlier threshold.
        iterations: ICP iterations.
        min_fitness: a registration with a lower inlier fraction is invalid.
        num_representative: how many best-scored points are reported as representative.
    """

    def __init__(
        self,
        max_distance_m: float = 0.5,
        iterations: int = 30,
        min_fitness: float = 0.3,
        num_representative: int = 64,
    ) -> None:
        self.max_distance_m = max_distance_m
        self.iterations = iterations
        self.min_fitness = min_fitness
        self.num_representative = num_representative
        self.prepared_count = 0
        self.initials: list[np.ndarray | None] = []

    def prepare(self, cloud: np.ndarray) -> PreparedCloud:
        points = np.asarray(cloud, dtype=np.float64)[:, :3]
        if points.shape[0] < 3:
            from ropnet_core.errors import InputError

            raise InputError(f'need at least 3 points, got {points.shape[0]}')
        self.prepared_count += 1
        return PreparedCloud(points=points, tree=cKDTree(points))

    def register(
        self, source: PreparedCloud, target: PreparedCloud, initial: np.ndarray | None = None
    ) -> Registration:
        """ICP from identity; ``initial`` (a motion prior) is recorded, not used."""
        self.initials.append(initial)
        return self.icp_from(source, target, np.eye(4))[0]

    def icp_from(
        self, source: PreparedCloud, target: PreparedCloud, T_start: np.ndarray
    ) -> tuple[Registration, np.ndarray, np.ndarray]:
        """Point-to-point ICP from ``T_start`` (4, 4).

        Returns:
            ``(registration, moved (N, 3) source points at the result, inlier mask (N,))``.
        """
        start = time.perf_counter()
        T = np.array(T_start, dtype=np.float64)
        src = source.points
        for _ in range(self.iterations):
            moved = src @ T[:3, :3].T + T[:3, 3]
            dist, idx = target.tree.query(moved, distance_upper_bound=self.max_distance_m)
            keep = np.isfinite(dist)
            if keep.sum() < 3:
                break
            step = kabsch(moved[keep], target.points[idx[keep]])
            T = step @ T
            if np.linalg.norm(step[:3, 3]) < 1e-7:
                break
        moved = src @ T[:3, :3].T + T[:3, 3]
        dist, _ = target.tree.query(moved)
        inliers = dist < self.max_distance_m * 0.2
        fitness = float(inliers.mean())
        rmse = float(np.sqrt(np.mean(dist[inliers] ** 2))) if inliers.any() else float('inf')
        score = np.exp(-((dist / (self.max_distance_m * 0.2)) ** 2)).astype(np.float32)
        representative = np.argsort(-score)[: self.num_representative]
        valid = fitness >= self.min_fitness
        registration = Registration(
            T_target_source=T,
            overlap_score=score,
            representative_idx=representative,
            fitness=fitness,
            inlier_rmse=rmse,
            valid=valid,
            reason='' if valid else f'fitness {fitness:.2f} < {self.min_fitness}',
            timings_s={'icp': time.perf_counter() - start},
        )
        return registration, moved, inliers


class ScriptedRegistrar:
    """Returns preset registrations in order; records what it was asked."""

    def __init__(self, registrations: list[Registration]) -> None:
        self.registrations = list(registrations)
        self.calls: list[tuple[object, object]] = []
        self.initials: list[np.ndarray | None] = []

    def prepare(self, cloud: np.ndarray) -> np.ndarray:
        return np.asarray(cloud)

    def register(
        self, source: object, target: object, initial: np.ndarray | None = None
    ) -> Registration:
        self.calls.append((source, target))
        self.initials.append(initial)
        return self.registrations.pop(0)


def kabsch(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform minimising ``sum ||R src + t - tgt||^2`` (det R = +1)."""
    mu_s, mu_t = src.mean(0), tgt.mean(0)
    U, _, Vt = np.linalg.svd((src - mu_s).T @ (tgt - mu_t))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, mu_t - R @ mu_s
    return T


def make_transform(
    rotvec_deg: tuple[float, float, float], translation_m: tuple[float, float, float]
) -> np.ndarray:
    """(4, 4) transform from a rotation vector (degrees) and a translation (m)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(rotvec_deg)).as_matrix()
    T[:3, 3] = translation_m
    return T


def synthetic_scene(num_points: int = 3000, seed: int = 0) -> np.ndarray:
    """(N, 3) points of a room: floor, three walls and two boxes (m), non-symmetric."""
    rng = np.random.default_rng(seed)
    n = num_points // 6
    floor = np.c_[rng.uniform(-6, 6, n), rng.uniform(-4, 4, n), np.full(n, -1.0)]
    wall_x = np.c_[np.full(n, 6.0), rng.uniform(-4, 4, n), rng.uniform(-1, 2, n)]
    wall_y = np.c_[rng.uniform(-6, 6, n), np.full(n, 4.0), rng.uniform(-1, 2, n)]
    wall_y2 = np.c_[rng.uniform(-6, 1, n), np.full(n, -4.0), rng.uniform(-1, 2, n)]
    box1 = rng.uniform([1.0, -1.0, -1.0], [2.0, 0.5, 0.5], (n, 3))
    box2 = rng.uniform([-3.0, 1.0, -1.0], [-2.2, 2.5, 1.2], (num_points - 5 * n, 3))
    return np.vstack([floor, wall_x, wall_y, wall_y2, box1, box2])


def scene_in_sensor(scene: np.ndarray, T_world_sensor: np.ndarray) -> np.ndarray:
    """The world points seen from a sensor with pose ``T_world_sensor``."""
    T_sensor_world = np.linalg.inv(T_world_sensor)
    return scene @ T_sensor_world[:3, :3].T + T_sensor_world[:3, 3]
