"""The local map's small_gicp backend: known motions recovered, parity with the numpy backend."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_deskew_replay import LIDAR
from test_odometry_map import CountingRegistrar, map_tracker, position_errors, track

from ropnet_core import small_gicp_backend
from ropnet_core.errors import InputError
from ropnet_ros.odometry_map import MapTracking, resolve_backend
from ropnet_ros.odometry_types import MapTrackingConfig
from ropnet_ros.scenes import make_scenario
from ropnet_ros.simulate import simulate_frames


def room(num_points: int = 20000, seed: int = 0) -> np.ndarray:
    """(N, 3) points on a floor, three walls and two faces of a box (a 20 m x 16 m room)."""
    rng = np.random.default_rng(seed)
    n = num_points // 5
    floor = np.c_[rng.uniform(-10, 10, n), rng.uniform(-8, 8, n), np.zeros(n)]
    wall_x = np.c_[np.full(n, 10.0), rng.uniform(-8, 8, n), rng.uniform(0, 4, n)]
    wall_y = np.c_[rng.uniform(-10, 10, n), np.full(n, 8.0), rng.uniform(0, 4, n)]
    wall_back = np.c_[np.full(n, -10.0), rng.uniform(-8, 8, n), rng.uniform(0, 4, n)]
    box = np.c_[rng.uniform(2, 4, n), rng.uniform(-3, -1, n), rng.uniform(0, 2, n)]
    box[: n // 2, 0] = 2.0
    box[n // 2 :, 1] = -1.0
    # Off the voxel grid: surfaces exactly on voxel faces are not what a sensor sees.
    return np.concatenate([floor, wall_x, wall_y, wall_back, box]) + (0.37, 0.41, 0.23)


def test_without_small_gicp_auto_is_numpy_and_small_gicp_is_refused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(small_gicp_backend, 'load_small_gicp', lambda: None)
    assert resolve_backend('auto') == 'numpy'
    assert resolve_backend('numpy') == 'numpy'
    with pytest.raises(InputError, match='needs small_gicp'):
        resolve_backend('small_gicp')
    with pytest.raises(InputError, match='must be one of'):
        resolve_backend('open3d')
    assert MapTracking(MapTrackingConfig()).backend == 'numpy'


def test_auto_takes_small_gicp_where_it_is_installed() -> None:
    pytest.importorskip('small_gicp')
    assert resolve_backend('auto') == 'small_gicp'
    tracking = MapTracking(MapTrackingConfig(backend='auto', num_threads=1))
    assert tracking.backend == 'small_gicp' and not tracking.ready


@pytest.mark.parametrize(
    ('rotvec_deg', 'translation_m'),
    [((0.0, 0.0, 4.0), (0.4, -0.3, 0.05)), ((1.0, -1.5, -3.0), (-0.5, 0.2, -0.1))],
)
def test_a_known_motion_is_recovered_from_a_prediction_off_by_a_fifth_of_a_voxel(
    rotvec_deg: tuple[float, float, float], translation_m: tuple[float, float, float]
) -> None:
    pytest.importorskip('small_gicp')
    config = small_gicp_backend.GaussianMapConfig(voxel_size_m=1.0)
    gaussian_map = small_gicp_backend.GaussianMap(config)
    gaussian_map.update(small_gicp_backend.prepare_frame(room(seed=0), config), np.eye(4))
    T_true = np.eye(4)
    T_true[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T_true[:3, 3] = translation_m
    # The same room seen from T_true: its points in that sensor's frame.
    world = room(seed=1)
    source = (world - T_true[:3, 3]) @ T_true[:3, :3]
    frame = small_gicp_backend.prepare_frame(source, config)
    # The prediction: 0.2 m and 1 degree from the truth.
    T_init = T_true.copy()
    T_init[:3, :3] = Rotation.from_rotvec(np.radians([0.0, 0.0, 1.0])).as_matrix() @ T_true[:3, :3]
    T_init[:3, 3] += (0.15, -0.1, 0.08)
    alignment = small_gicp_backend.register_to_gaussian_map(
        frame, gaussian_map, T_init, fitness_dist=0.5
    )
    T = alignment.icp.T_target_source
    angle = np.degrees(Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).magnitude())
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.02
    assert angle < 0.1
    assert alignment.icp.fitness > 0.9
    assert alignment.icp.inlier_rmse < 0.5 * alignment.icp.initial_rmse
    assert alignment.inlier.shape == (frame.points.shape[0],)
    eigenvalues = np.linalg.eigvalsh(alignment.information)
    assert alignment.information.shape == (6, 6) and eigenvalues.min() > 0.0


def test_an_empty_map_is_refused() -> None:
    pytest.importorskip('small_gicp')
    config = small_gicp_backend.GaussianMapConfig(voxel_size_m=0.5)
    frame = small_gicp_backend.prepare_frame(room(2000), config)
    with pytest.raises(InputError, match='empty'):
        small_gicp_backend.register_to_gaussian_map(
            frame, small_gicp_backend.GaussianMap(config), np.eye(4), fitness_dist=0.25
        )


def test_the_voxel_count_stays_within_the_stated_bound() -> None:
    pytest.importorskip('small_gicp')
    config = small_gicp_backend.GaussianMapConfig(voxel_size_m=0.5, lru_horizon=5)
    gaussian_map = small_gicp_backend.GaussianMap(config)
    largest = 0
    for k in range(40):
        # A sensor moving 2 m a frame along a long corridor of fresh geometry.
        points = room(4000, seed=k) + [2.0 * k, 0.0, 0.0]
        frame = small_gicp_backend.prepare_frame(points, config)
        largest = max(largest, frame.points.shape[0])
        gaussian_map.update(frame, np.eye(4))
        assert gaussian_map.num_voxels <= config.max_voxels(largest)


@pytest.fixture(scope='module')
def street_frames() -> list:
    """30 sweeps of a rolling-shutter LiDAR down the simulated street at 10 Hz (5 m/s)."""
    scenario = make_scenario('street', 3, 3.0, rolling_shutter=True, speed_m_s=5.0)
    scenario = dataclasses.replace(scenario, sensor=LIDAR)
    return list(simulate_frames(scenario, 30, seed=3))


def test_both_backends_track_the_street_alike(street_frames: list) -> None:
    pytest.importorskip('small_gicp')
    errors = {}
    for backend in ('numpy', 'small_gicp'):
        registrar = CountingRegistrar()
        tracker = map_tracker(registrar, backend)
        assert tracker.local_map is not None and tracker.local_map.backend == backend
        results = track(tracker, street_frames)
        assert all(r.status.value in ('first', 'ok') for r in results)
        assert tracker.num_map_registrations >= len(street_frames) - 3
        errors[backend] = position_errors(results, street_frames)
        overlap = results[-1].registration.overlap_score
        assert overlap.shape == (len(street_frames[-1].points),)
        assert 0.5 < float(overlap.mean()) <= 1.0
    # The start-up sweep is the registrar's; then 30 sweeps at 5 m/s (15 m) drift less than
    # 0.1 m with either map (it holds a deskewed sweep from the second on).
    np.testing.assert_allclose(errors['small_gicp'][:2], errors['numpy'][:2], atol=5e-3)
    assert errors['small_gicp'].max() < 0.1 and errors['numpy'].max() < 0.1


@pytest.mark.parametrize('backend', ['numpy', 'small_gicp'])
def test_the_map_takes_over_from_the_second_sweep(street_frames: list, backend: str) -> None:
    if backend == 'small_gicp':
        pytest.importorskip('small_gicp')
    # The first sweep comes before any motion is known and cannot be deskewed; the registrar
    # registers the second, and the second enters the map deskewed with the motion it found.
    tracker = map_tracker(CountingRegistrar(), backend)
    results = track(tracker, street_frames[:5])
    assert [r.registered_to for r in results[1:]] == ['frame'] + ['local_map'] * 3
    assert tracker.num_frame_registrations == 1
