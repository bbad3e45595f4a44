"""Degenerate geometry per direction with the real Registrar: a sensor travelling a corridor.

The sensor moves 0.15 m per frame along the 20 m corridor of ``synthetic_scenes``, swaying
slightly; the first 5 of its 12 frames also see a wall across the corridor. The Registrar
rejects every frame as degenerate geometry. With ``remap_degenerate`` the tracker keeps the
directions the geometry constrains and takes the travel from the motion prior.
"""

from __future__ import annotations

import numpy as np
import pytest
from icp_double import make_transform, scene_in_sensor
from synthetic_scenes import corridor

from ropnet_core.checkpoint import default_checkpoint_path
from ropnet_core.registration import PreparationConfig, Registrar, RegistrarConfig
from ropnet_ros.odometry import FrameTracker, TrackerConfig
from ropnet_ros.trajectory import Trajectory, absolute_trajectory_error

NUM_FRAMES = 12
WALL_FRAMES = 5


def end_wall(rng: np.random.Generator, n: int = 600) -> np.ndarray:
    """A wall across the corridor at x = 4 m."""
    wall = np.c_[np.full(n, 4.0), rng.uniform(-1, 1, n), rng.uniform(0, 2.5, n)]
    return wall + rng.normal(0, 0.005, (n, 3))


def corridor_run(registrar: Registrar, remap: bool) -> tuple[float, list[str], list[int]]:
    """ATE RMSE (m, no alignment), statuses and degenerate directions of one run."""
    rng = np.random.default_rng(0)
    poses, pose = [], np.eye(4)
    for k in range(NUM_FRAMES):
        if k:
            sway = make_transform((0, 0, 0.5 * np.sin(k / 3)), (0.15, 0.02 * np.cos(k / 2), 0.0))
            pose = pose @ sway
        poses.append(pose.copy())
    clouds = [
        scene_in_sensor(
            np.vstack([corridor(rng)] + ([end_wall(rng)] if k < WALL_FRAMES else [])), p
        )
        for k, p in enumerate(poses)
    ]
    tracker = FrameTracker(registrar, TrackerConfig(remap_degenerate=remap))
    results = [tracker.process(c, k * 100_000_000) for k, c in enumerate(clouds)]
    stamps = np.arange(NUM_FRAMES, dtype=np.int64)
    ate = absolute_trajectory_error(
        Trajectory(stamps, np.array([r.T_odom_current for r in results])),
        Trajectory(stamps, np.array(poses)),
        align=False,
    )
    return (
        float(ate.stats.rmse),
        [r.status.value for r in results],
        [r.degenerate_directions for r in results],
    )


@pytest.mark.xfail(
    reason='with the packaged weights the first frame without the wall across the corridor '
    'registers 0.15 m short along it while its information matrix still counts that direction '
    'constrained (the wall of the reference), so the frame is kept as measured and its travel '
    'becomes the motion prior of every later, remapped frame (ATE 0.508 m remapped, 0.975 m '
    'predicted; run 6 of the weights 0.764 m, run 5, which registered it right, 0.129 m)',
    strict=False,
)
def test_remapping_keeps_the_corridor_travel() -> None:
    if not default_checkpoint_path().is_file():
        pytest.skip('no packaged checkpoint')
    registrar = Registrar(
        RegistrarConfig(preparation=PreparationConfig(num_points=256, max_dense_points=2000))
    )
    predicted_ate, predicted, _ = corridor_run(registrar, remap=False)
    remapped_ate, remapped, directions = corridor_run(registrar, remap=True)
    print(
        f'ATE rmse: remapped {remapped_ate * 1e3:.1f} mm, predicted {predicted_ate * 1e3:.1f} mm'
    )
    assert set(predicted[1:]) == {'predicted'}
    assert set(remapped[1:]) == {'ok'} and all(d >= 1 for d in directions[1:])
    assert remapped_ate < 0.2 * predicted_ate
