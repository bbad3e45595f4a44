"""Ill-posed scenes through ``register_node``: a single plane, a corridor, a sphere, empty frames.

In these scenes part of the motion cannot be observed (in-plane translation and yaw, travel
along the corridor, every rotation inside a sphere), so a registration may fit the points
perfectly (fitness near 1) and still be arbitrary along the unobservable directions. The
sensor stands still and every frame is a fresh noisy scan, so the true motion is zero: the node
must report such frames as invalid (or register them as no motion) and its pose must not jump.

Registrars, alone and behind :class:`DegeneracyGate`, a reference of the check that
``ropnet_core.registration.Registrar`` now makes itself (``min_condition_ratio``: the smallest
eigenvalue of the point-to-plane information matrix relative to the largest):
    * the ICP double (point-to-point from the identity, validity by fitness only);
    * ``ropnet_core.registration.Registrar`` with a randomly initialised ROPNet saved as a
      checkpoint in tmp_path (and the packaged checkpoint where it exists).
Alone, the ICP double fits these scenes with fitness near 1 and the pose jumps by centimetres
and degrees per frame: strict xfails that document what fitness alone misses. The Registrar,
alone or gated, reports every frame after the first as invalid and the pose does not move.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
import torch
from icp_double import IcpRegistrar, synthetic_scene
from nav_msgs.msg import Odometry
from rclpy.context import Context
from scipy.spatial.transform import Rotation
from synthetic_scenes import SMALL_MODEL, corridor, plane, sphere
from test_fuzz_node import (
    RecordingBroadcaster,
    RecordingPublisher,
    assert_finite_message,
    cloud_msg,
)

from ropnet_core.checkpoint import default_checkpoint_path, save_checkpoint
from ropnet_core.model import ROPNet
from ropnet_core.registration import NetworkConfig, PreparationConfig, Registrar, RegistrarConfig
from ropnet_ros.register_node import RegisterNode

PREPARATION = PreparationConfig(num_points=256, max_dense_points=2000)
NUM_FRAMES = 6
MAX_STEP_M = 0.03
MAX_STEP_DEG = 0.5
"""A still sensor: from one published pose to the next the node may move by noise, never more
than this (the ungated Registrar jumps by 0.1-0.3 m and 3-10 degrees)."""
MIN_CONDITIONING = 0.03
"""Gate threshold: the probe scenes give ~0.11 (room), ~9e-3 (corridor), ~2e-3 (sphere) and
~4e-5 (plane) with 5 mm noise."""
_namespaces = itertools.count()


def ropnet_config(checkpoint: Path) -> RegistrarConfig:
    """The probe registrar's config on ``checkpoint``."""
    return RegistrarConfig(
        network=NetworkConfig(checkpoint=str(checkpoint)), preparation=PREPARATION
    )


# Scenes (m), each call a fresh noisy scan of the same surfaces --------------------------------


def room(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """The well-posed control: floor, three walls and two boxes."""
    return synthetic_scene(n, seed=int(rng.integers(1000))) + rng.normal(0, 0.005, (n, 3))


ILL_POSED: dict[str, Callable[[np.random.Generator], np.ndarray]] = {
    'plane': plane,
    'corridor': corridor,
    'sphere': sphere,
}


# The proposed Registrar check -----------------------------------------------------------------


def target_normals(target: Any, idx: np.ndarray, k: int = 10) -> np.ndarray:
    """(M, 3) unit normals of the target points ``idx``: the prepared cloud's own, or PCA over
    their ``k`` nearest target points (for registrars whose clouds carry none)."""
    normals = getattr(target, 'normals', None)
    if normals is not None:
        return normals[idx]
    _, neighbours = target.tree.query(target.points[idx], k=k)
    patches = target.points[neighbours] - target.points[neighbours].mean(axis=1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum('mki,mkj->mij', patches, patches))
    return vectors[:, :, 0]


def conditioning(
    source: np.ndarray, target: Any, T_target_source: np.ndarray, max_distance_m: float
) -> float:
    """How well the matched geometry pins all six degrees of freedom, in [0, 1].

    The ratio of the smallest to the largest eigenvalue of ``J^T J / N``, ``J_i = [(p_i - c) x
    n_i / s, n_i]``: the point-to-plane Jacobian of the source points ``p_i`` moved by
    ``T_target_source`` against the normals ``n_i`` of their nearest target points (within
    ``max_distance_m``), rotation about the centroid ``c`` scaled by the RMS arm ``s`` so that
    the ratio has no unit. 0 when a direction is unconstrained (or nothing matched).

    Args:
        source: (N, 3) source points (m).
        target: a prepared cloud with ``points`` (M, 3), ``tree`` and optionally ``normals``.
        T_target_source: (4, 4) the registration to judge.
        max_distance_m: correspondence gate (m).
    """
    moved = source @ T_target_source[:3, :3].T + T_target_source[:3, 3]
    dist, idx = target.tree.query(moved, distance_upper_bound=max_distance_m)
    matched = np.isfinite(dist)
    if matched.sum() < 6:
        return 0.0
    p, n = moved[matched], target_normals(target, idx[matched])
    arm = p - p.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.einsum('ij,ij->i', arm, arm)))) or 1.0
    J = np.concatenate([np.cross(arm, n) / spread, n], axis=1)
    eigenvalues = np.linalg.eigvalsh(J.T @ J / J.shape[0])
    return float(max(eigenvalues[0], 0.0) / eigenvalues[-1]) if eigenvalues[-1] > 0 else 0.0


class DegeneracyGate:
    """A registrar whose valid registrations are also checked for degenerate geometry.

    Args:
        registrar: the ``ropnet_core`` Registrar or the ICP double.
        min_conditioning: registrations below this :func:`conditioning` are invalid.
        max_distance_m: correspondence gate of the check (m); None: the Registrar's ICP gate
            (``refine_max_corr_voxels`` voxels).
    """

    def __init__(
        self,
        registrar: Any,
        min_conditioning: float = MIN_CONDITIONING,
        max_distance_m: float | None = None,
    ) -> None:
        self.registrar = registrar
        self.min_conditioning = min_conditioning
        self.max_distance_m = max_distance_m
        self.last_conditioning = float('nan')

    def prepare(self, cloud: np.ndarray) -> Any:
        return self.registrar.prepare(cloud)

    def register(self, source: Any, target: Any, initial: Any = None) -> Any:
        registration = self.registrar.register(source, target, initial)
        distance = self.max_distance_m
        if distance is None:
            distance = self.registrar.config.refine.max_corr_voxels * max(
                source.voxel_size_m, target.voxel_size_m
            )
        self.last_conditioning = conditioning(
            source.points, target, registration.T_target_source, distance
        )
        if registration.valid and self.last_conditioning < self.min_conditioning:
            return dataclasses.replace(
                registration,
                valid=False,
                reason=f'degenerate geometry: conditioning {self.last_conditioning:.2g} < '
                f'{self.min_conditioning}',
            )
        return registration


def gated_icp() -> DegeneracyGate:
    return DegeneracyGate(IcpRegistrar(), max_distance_m=0.3)


# Fixtures --------------------------------------------------------------------------------------


@pytest.fixture(scope='module')
def context() -> Iterator[Context]:
    ctx = Context()
    rclpy.init(context=ctx, domain_id=100 + (os.getpid() + 71) % 100)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.fixture(scope='module')
def random_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp('ckpt') / 'random.pt', ROPNet(SMALL_MODEL))


@pytest.fixture(scope='module', params=['random', 'packaged'])
def ropnet_registrar(request: pytest.FixtureRequest, random_checkpoint: Path) -> Registrar:
    """The real Registrar on the random checkpoint, or on the packaged one when it exists."""
    if request.param == 'packaged':
        if not default_checkpoint_path().is_file():
            pytest.skip('no packaged checkpoint (ropnet_core/weights/ropnet_default.pt) yet')
        return Registrar(RegistrarConfig(preparation=PREPARATION))
    return Registrar(ropnet_config(random_checkpoint))


class Run:
    """The node on a still sensor: statuses, reasons and the published poses."""

    def __init__(self, context: Context, registrar: Any) -> None:
        self.published: list[Any] = []
        self.node = RegisterNode(
            registrar,
            tf_broadcaster=RecordingBroadcaster([]),
            threaded=False,
            context=context,
            namespace=f'/ill{next(_namespaces)}',
        )
        self.node.odometry_pub = RecordingPublisher(self.node.odometry_pub, self.published)
        self.node.relative_pub = RecordingPublisher(self.node.relative_pub, self.published)
        self.statuses: list[str] = []
        self.reasons: list[str] = []

    def feed(self, points: np.ndarray, index: int) -> None:
        result = self.node.process_cloud(cloud_msg(points, 10**9 + index * 10**8))
        self.statuses.append('refused' if result is None else result.status.value)
        self.reasons.append('' if result is None else result.reason)

    def largest_step(self) -> tuple[float, float]:
        """Largest motion (m, deg) between consecutive published poses (the first: identity)."""
        for msg in self.published:
            assert_finite_message(msg)
        poses = [np.eye(4)]
        for msg in self.published:
            if isinstance(msg, Odometry):
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                T = np.eye(4)
                T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
                T[:3, 3] = [p.x, p.y, p.z]
                poses.append(T)
        steps = [np.linalg.inv(a) @ b for a, b in itertools.pairwise(poses)]
        translation = max((np.linalg.norm(T[:3, 3]) for T in steps), default=0.0)
        rotation = max(
            (np.degrees(Rotation.from_matrix(T[:3, :3]).magnitude()) for T in steps), default=0.0
        )
        return float(translation), float(rotation)

    def close(self) -> None:
        self.node.destroy_node()


@pytest.fixture
def run_scene(context: Context) -> Iterator[Callable[..., Run]]:
    runs: list[Run] = []

    def run(
        registrar: Any,
        scene: Callable[[np.random.Generator], np.ndarray],
        frames: int = NUM_FRAMES,
    ) -> Run:
        runs.append(Run(context, registrar))
        rng = np.random.default_rng(7)
        for index in range(frames):
            runs[-1].feed(scene(rng), index)
        return runs[-1]

    yield run
    for r in runs:
        r.close()


# Tests -----------------------------------------------------------------------------------------


@pytest.mark.parametrize('scene', ILL_POSED)
def test_gated_icp_double_reports_invalid_and_keeps_the_pose(run_scene, scene: str) -> None:
    run = run_scene(gated_icp(), ILL_POSED[scene])
    assert run.statuses == ['first'] + ['predicted'] * (NUM_FRAMES - 1), run.reasons
    assert run.largest_step() == (0.0, 0.0)


@pytest.mark.parametrize('scene', ILL_POSED)
def test_gated_registrar_reports_invalid_and_keeps_the_pose(
    run_scene, ropnet_registrar, scene: str
) -> None:
    run = run_scene(DegeneracyGate(ropnet_registrar), ILL_POSED[scene])
    assert run.statuses[0] == 'first'
    assert set(run.statuses[1:]) == {'predicted'}, run.statuses
    assert all(reason.startswith('degenerate geometry') for reason in run.reasons[1:])
    assert run.largest_step() == (0.0, 0.0)
    # max_invalid_in_row (5) invalid frames in a row made the current frame the reference.
    assert run.node.stats.invalid == NUM_FRAMES - 1
    assert run.node.stats.reinitialisations == 1
    assert run.node.stats.last_reason.startswith('degenerate geometry')


def test_gate_accepts_the_well_posed_room(run_scene, ropnet_registrar) -> None:
    gate = DegeneracyGate(ropnet_registrar)
    run = run_scene(gate, room)
    assert run.statuses == ['first'] + ['ok'] * (NUM_FRAMES - 1), run.reasons
    assert gate.last_conditioning > 2 * MIN_CONDITIONING
    translation, rotation = run.largest_step()
    assert translation < MAX_STEP_M and rotation < MAX_STEP_DEG


@pytest.mark.parametrize(
    'kind',
    [
        pytest.param(
            'icp',
            marks=pytest.mark.xfail(
                strict=True,
                reason='the ICP double judges by fitness alone: ill-posed scenes fit well '
                'and the pose jumps (docs/hardening.md)',
            ),
        ),
        'ropnet',
    ],
)
@pytest.mark.parametrize('scene', ILL_POSED)
def test_ungated_registrar_keeps_the_pose_on_ill_posed_scenes(
    run_scene, random_checkpoint, scene: str, kind: str
) -> None:
    """Without :class:`DegeneracyGate`: the Registrar's own condition-ratio check suffices."""
    registrar = IcpRegistrar() if kind == 'icp' else Registrar(ropnet_config(random_checkpoint))
    run = run_scene(registrar, ILL_POSED[scene])
    translation, rotation = run.largest_step()
    assert translation < MAX_STEP_M and rotation < MAX_STEP_DEG, (translation, rotation)
    if kind == 'ropnet':
        assert run.statuses == ['first'] + ['predicted'] * (NUM_FRAMES - 1), run.statuses
        assert all(reason.startswith('degenerate geometry') for reason in run.reasons[1:])


@pytest.mark.parametrize('kind', ['icp', 'ropnet'])
def test_empty_and_unusable_frames_are_refused_and_the_pose_kept(
    run_scene, random_checkpoint, kind: str
) -> None:
    registrar = gated_icp() if kind == 'icp' else Registrar(ropnet_config(random_checkpoint))
    still = synthetic_scene(3000)
    frames = [
        still,
        np.zeros((0, 3)),
        np.full((500, 3), np.nan),
        np.ones((500, 3)),
        np.c_[np.linspace(0, 1, 500), np.zeros(500), np.zeros(500)],
        still,
    ]
    run = run_scene(registrar, lambda _: frames.pop(0), frames=len(frames))
    assert run.statuses[0] == 'first' and run.statuses[-1] == 'ok', run.statuses
    # Empty and all-NaN frames never reach the registrar's result; ROPNet's prepare also
    # refuses coincident and collinear points; the ICP double fits the line into a box face
    # (fitness >= 0.3) and only the gate makes it invalid.
    assert run.statuses[1:3] == ['refused', 'refused']
    assert run.statuses[3:5] == (['refused'] * 2 if kind == 'ropnet' else ['predicted'] * 2)
    assert run.largest_step() == pytest.approx((0.0, 0.0), abs=1e-6)
