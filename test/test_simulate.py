"""Ray casting, sensors, scenarios and the ``ropnet-simulate`` bag writer."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore
from scipy.spatial import cKDTree

from ropnet_core.errors import DatasetError, InputError
from ropnet_ros.messages import stamp_to_ns
from ropnet_ros.pointcloud2 import cloud_to_xyz
from ropnet_ros.scenes import (
    Box,
    Cylinder,
    DepthCamera,
    Plane,
    Scene,
    Sphere,
    SpinningLidar,
    cast_rays,
    look_at,
    make_scenario,
    scan,
    street_scenario,
    turntable_scenario,
)
from ropnet_ros.simulate import (
    GROUND_TRUTH_TOPIC,
    POINTS_TOPIC,
    SENSOR_FRAME,
    frame_stamps_ns,
    main,
    simulate_frames,
    write_simulation,
)
from ropnet_ros.trajectory import read_tum

SMALL_CAMERA = DepthCamera(width=40, height=30)
SMALL_LIDAR = SpinningLidar(num_beams=8, num_azimuths=180)


def _unit(vectors: list[list[float]]) -> np.ndarray:
    array = np.asarray(vectors, dtype=np.float64)
    return array / np.linalg.norm(array, axis=1, keepdims=True)


def _rotation_z(angle_rad: float) -> tuple:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))


def _to_world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return points.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


# Ray casting ----------------------------------------------------------------------------------


def test_each_primitive_gives_the_analytic_distance():
    scene = Scene(
        [
            Box(center=(5, 0, 0), half_extents=(1, 1, 1)),
            Sphere(center=(0, 5, 0), radius=1.5),
            Cylinder(base=(0, 0, 4), axis=(0, 0, 1), radius=1, height=2),
            Cylinder(base=(-6, -1, 0), axis=(0, 1, 0), radius=0.5, height=2),
            Plane(point=(0, 0, -3), normal=(0, 0, 1)),
        ]
    )
    directions = _unit([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, -1], [-1, 0, 0], [0, -1, 0]])
    ranges = cast_rays(scene, np.zeros(3), directions)
    # box face, sphere front, cylinder bottom cap, plane, lying cylinder side, nothing
    np.testing.assert_allclose(ranges[:5], [4.0, 3.5, 4.0, 3.0, 5.5], atol=1e-12)
    assert ranges[5] == np.inf


def test_cylinder_side_and_oblique_box_hits():
    scene = Scene([Cylinder(base=(3, 0, -1), axis=(0, 0, 1), radius=1, height=2)])
    ranges = cast_rays(scene, np.zeros(3), _unit([[1, 0, 0], [1, 0, 0.5], [1, 0, 0.2]]))
    # along x: side at 2; rising 1 in 2: over the top edge (z=1 at x=2 is exactly the rim).
    assert ranges[0] == pytest.approx(2.0)
    assert ranges[1] == pytest.approx(math.hypot(2.0, 1.0))
    assert ranges[2] == pytest.approx(math.hypot(2.0, 0.4))
    rotated = Scene(
        [Box(center=(5, 0, 0), half_extents=(1, 1, 1), rotation=_rotation_z(math.pi / 4))]
    )
    # A box turned 45 deg shows its edge: nearest point at 5 - sqrt(2).
    assert cast_rays(rotated, np.zeros(3), _unit([[1, 0, 0]]))[0] == pytest.approx(
        5 - math.sqrt(2)
    )


def test_nearest_hit_wins_so_objects_occlude():
    scene = Scene(
        [Box(center=(10, 0, 0), half_extents=(1, 5, 5)), Sphere(center=(5, 0, 0), radius=1)]
    )
    ranges = cast_rays(scene, np.zeros(3), _unit([[1, 0, 0], [1, 0.5, 0]]))
    assert ranges[0] == pytest.approx(4.0)
    assert ranges[1] == pytest.approx(9 * math.hypot(1, 0.5))


def test_rays_starting_inside_see_the_exit_and_culling_keeps_near_hits():
    scene = Scene(
        [Sphere(center=(0, 0, 0), radius=2), Box(center=(100, 0, 0), half_extents=(1, 1, 1))]
    )
    assert cast_rays(scene, np.zeros(3), _unit([[0, 1, 0]]))[0] == pytest.approx(2.0)
    far = cast_rays(scene, np.array([3.0, 0, 0]), _unit([[1, 0, 0]]), max_range_m=50.0)
    assert far[0] == np.inf
    assert cast_rays(scene, np.array([3.0, 0, 0]), _unit([[1, 0, 0]]))[0] == pytest.approx(96.0)


def test_bad_input_is_refused():
    scene = Scene([Sphere(center=(0, 0, 0), radius=1)])
    with pytest.raises(InputError, match='directions must be'):
        cast_rays(scene, np.zeros(3), np.zeros((4, 2)))
    with pytest.raises(InputError, match='origin must be'):
        cast_rays(scene, np.array([np.nan, 0, 0]), _unit([[1, 0, 0]]))
    with pytest.raises(InputError, match='sphere_radii'):
        Scene([Sphere(center=(0, 0, 0), radius=-1)])
    with pytest.raises(InputError, match='axis'):
        Scene([Cylinder(base=(0, 0, 0), axis=(0, 0, 0), radius=1, height=1)])
    with pytest.raises(InputError, match='unknown scene'):
        make_scenario('moon')


# Sensors and scans ----------------------------------------------------------------------------


def test_sensor_ray_patterns():
    camera = DepthCamera(width=8, height=6, fov_x_deg=90.0)
    rays = camera.ray_directions()
    assert rays.shape == (48, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0)
    assert np.all(rays[:, 2] > 0)
    # Pixel centres: the outermost columns sit half a pixel inside the 45 deg half-angle.
    assert np.degrees(np.arctan2(rays[:, 0], rays[:, 2])).max() == pytest.approx(
        np.degrees(np.arctan(7 / 8))
    )
    lidar = SpinningLidar(
        num_beams=4, num_azimuths=10, min_elevation_deg=-10, max_elevation_deg=20
    )
    rays = lidar.ray_directions()
    assert rays.shape == (40, 3)
    elevations = np.degrees(np.arcsin(rays[:, 2]))
    assert elevations.min() == pytest.approx(-10) and elevations.max() == pytest.approx(20)


def test_look_at_builds_an_optical_frame():
    pose = look_at(np.array([2.0, 0, 0]), np.zeros(3))
    np.testing.assert_allclose(pose[:3, 2], [-1, 0, 0], atol=1e-12)  # z forward
    np.testing.assert_allclose(pose[:3, 1], [0, 0, -1], atol=1e-12)  # y down
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)


def test_noise_free_scan_points_lie_on_the_surface_in_range():
    scene = Scene([Plane(point=(0, 0, 0), normal=(0, 0, 1))])
    lidar = SpinningLidar(num_beams=8, num_azimuths=90, max_range_m=20.0)
    pose = np.eye(4)
    pose[:3, :3] = np.asarray(_rotation_z(0.3))
    pose[:3, 3] = (1.0, 2.0, 1.8)
    points = scan(scene, lidar, pose, np.random.default_rng(0), noise=False)
    assert points.dtype == np.float32 and points.shape[1] == 3 and len(points) > 0
    np.testing.assert_allclose(_to_world(points, pose)[:, 2], 0.0, atol=1e-5)
    ranges = np.linalg.norm(points, axis=1)
    assert ranges.min() >= lidar.min_range_m and ranges.max() <= lidar.max_range_m
    # Only the beams below the horizon whose ground hit lies within 20 m see the plane.
    elevations = np.radians(np.linspace(-15, 15, 8))
    expected_beams = np.sum((elevations < 0) & (1.8 / np.sin(np.abs(elevations)) <= 20.0))
    assert expected_beams == 3 and len(points) == 90 * expected_beams


@pytest.mark.parametrize('name', ['turntable', 'street'])
def test_scans_are_finite_in_range_and_noisy_around_the_surface(name):
    sensor = SMALL_CAMERA if name == 'turntable' else SMALL_LIDAR
    scenario = (
        turntable_scenario(0, sensor) if name == 'turntable' else street_scenario(0, 1.0, sensor)
    )
    pose = scenario.pose_at(0.0)
    clean = scan(scenario.scene, sensor, pose, np.random.default_rng(1), noise=False)
    noisy = scan(scenario.scene, sensor, pose, np.random.default_rng(1))
    assert np.isfinite(noisy).all() and len(noisy) > 100
    ranges = np.linalg.norm(noisy, axis=1)
    assert ranges.min() >= sensor.min_range_m and ranges.max() <= sensor.max_range_m
    assert len(noisy) <= len(clean)
    distance, _ = cKDTree(clean).query(noisy)
    expected_sigma = (sensor.range_noise_sigma(np.linalg.norm(clean, axis=1))).mean()
    assert 0 < np.median(distance) < 5 * expected_sigma


# Sequences ------------------------------------------------------------------------------------


def test_frames_are_deterministic_by_seed_and_stamped_at_the_rate():
    scenario = turntable_scenario(0, SMALL_CAMERA)
    first = list(simulate_frames(scenario, 3, rate_hz=10.0, seed=4))
    again = list(simulate_frames(turntable_scenario(0, SMALL_CAMERA), 3, rate_hz=10.0, seed=4))
    other = list(simulate_frames(scenario, 3, rate_hz=10.0, seed=5))
    assert len(first) == 3
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.T_world_sensor, b.T_world_sensor)
    assert not np.array_equal(first[1].points, other[1].points)
    assert np.diff([f.stamp_ns for f in first]).tolist() == [100_000_000, 100_000_000]
    assert turntable_scenario(1).scene.primitives != turntable_scenario(0).scene.primitives
    stamps = frame_stamps_ns(4, rate_hz=3.0, start_ns=0)
    assert stamps.tolist() == [0, 333_333_333, 666_666_667, 1_000_000_000]
    with pytest.raises(InputError, match='rate_hz'):
        frame_stamps_ns(2, rate_hz=0.0)


@pytest.mark.parametrize(('name', 'perturbation_m'), [('turntable', 0.01), ('street', 0.1)])
def test_points_seen_in_two_frames_map_through_the_ground_truth(name, perturbation_m):
    """A point of frame k, moved to the world by the GT pose, is seen again from frame 0."""
    scenario = (
        turntable_scenario(0, SMALL_CAMERA)
        if name == 'turntable'
        else street_scenario(0, 1.0, SMALL_LIDAR)
    )
    frames = list(simulate_frames(scenario, 4, noise=False))
    origin = frames[0].T_world_sensor[:3, 3]

    def confirmed_fraction(pose: np.ndarray) -> float:
        world = _to_world(frames[3].points, pose)
        offsets = world - origin
        distance = np.linalg.norm(offsets, axis=1)
        seen = cast_rays(scenario.scene, origin, offsets / distance[:, None])
        return float(np.mean(np.abs(seen - distance) < 1e-3 * perturbation_m))

    assert confirmed_fraction(frames[3].T_world_sensor) > 0.8
    wrong = frames[3].T_world_sensor.copy()
    wrong[:3, 3] += perturbation_m
    assert confirmed_fraction(wrong) < 0.3


def test_consecutive_frames_overlap_partially_with_small_chamfer_distance():
    scenario = turntable_scenario(0, DepthCamera(width=80, height=60))
    frames = list(simulate_frames(scenario, 12, noise=False))

    def chamfer(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.mean(cKDTree(b).query(a)[0] ** 2) + np.mean(cKDTree(a).query(b)[0] ** 2))

    world = [_to_world(f.points, f.T_world_sensor) for f in frames]
    near = chamfer(world[0], world[1])
    shifted = world[1] + np.array([0.0, 0.0, 0.01])
    assert near < 0.6 * chamfer(world[0], shifted)
    # Overlap shrinks with the motion: each frame sees surfaces the other does not.
    overlap = [np.mean(cKDTree(world[k]).query(world[0])[0] < 0.01) for k in (1, 11)]
    assert 0.3 < overlap[1] < overlap[0] <= 1.0
    assert overlap[1] < 0.95


# Bags and the CLI -----------------------------------------------------------------------------


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_bag_holds_the_frames_and_the_ground_truth(tmp_path, storage):
    scenario = street_scenario(2, 0.3, SMALL_LIDAR)
    result = write_simulation(
        tmp_path / 'run', num_frames=4, seed=2, storage=storage, scenario=scenario
    )
    frames = list(simulate_frames(scenario, 4, seed=2))
    assert result.num_frames == 4 and not result.interrupted
    assert result.num_points == sum(len(f.points) for f in frames)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(result.bag_path) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics == {
            POINTS_TOPIC: 'sensor_msgs/msg/PointCloud2',
            GROUND_TRUTH_TOPIC: 'nav_msgs/msg/Odometry',
        }
        assert reader.message_count == 8
        clouds, truths = [], []
        for connection, timestamp, data in reader.messages():
            msg = typestore.deserialize_cdr(data, connection.msgtype)
            assert stamp_to_ns(msg.header.stamp) == timestamp
            (clouds if connection.topic == POINTS_TOPIC else truths).append(msg)
    for frame, cloud, truth in zip(frames, clouds, truths):
        assert cloud.header.frame_id == SENSOR_FRAME and truth.child_frame_id == SENSOR_FRAME
        assert stamp_to_ns(cloud.header.stamp) == frame.stamp_ns
        np.testing.assert_array_equal(cloud_to_xyz(cloud, dtype=np.float32).points, frame.points)
        position = truth.pose.pose.position
        np.testing.assert_allclose(
            [position.x, position.y, position.z], frame.T_world_sensor[:3, 3]
        )
    # The street moves at 3 m/s forward: the body twist says so.
    assert truths[2].twist.twist.linear.x == pytest.approx(3.0, rel=0.05)
    tum = read_tum(result.tum_path)
    np.testing.assert_array_equal(tum.stamps_ns, [f.stamp_ns for f in frames])
    np.testing.assert_allclose(tum.poses, np.stack([f.T_world_sensor for f in frames]), atol=1e-8)
    info = json.loads(result.info_path.read_text())
    assert info['scene'] == 'street' and info['frames'] == 4 and info['storage'] == storage


def test_cli_writes_and_refuses_an_existing_output_unless_overwrite(tmp_path, capsys):
    output = tmp_path / 'sim'
    args = [
        '--scene',
        'turntable',
        '--frames',
        '3',
        '--output',
        str(output),
        '--seed',
        '1',
        '--no-progress',
    ]
    assert main(args) == 0
    first = (output / 'ground_truth.tum').read_text()
    assert len(read_tum(output / 'ground_truth.tum')) == 3
    assert main(args) == 1
    assert 'exists; pass --overwrite' in capsys.readouterr().err
    (output / 'notes.txt').write_text('mine')
    assert main([*args, '--overwrite', '--rate-hz', '5']) == 0
    assert (output / 'notes.txt').read_text() == 'mine'
    stamps = read_tum(output / 'ground_truth.tum').stamps_ns
    assert np.diff(stamps).tolist() == [200_000_000, 200_000_000]
    assert (output / 'ground_truth.tum').read_text() != first


def test_write_simulation_refuses_bad_arguments(tmp_path):
    with pytest.raises(InputError, match='num_frames'):
        write_simulation(tmp_path / 'a', num_frames=0)
    with pytest.raises(InputError, match='storage'):
        write_simulation(tmp_path / 'b', num_frames=1, storage='bag')
    (tmp_path / 'file').write_text('x')
    with pytest.raises(DatasetError, match='not a folder'):
        write_simulation(tmp_path / 'file', num_frames=1, overwrite=True)
    assert not (tmp_path / 'a').exists() and not (tmp_path / 'b').exists()


def test_cli_rolling_shutter_street(tmp_path, capsys):
    output = tmp_path / 'rolling'
    args = ['--scene', 'street', '--frames', '2', '--output', str(output), '--no-progress']
    assert main([*args, '--rolling-shutter', '--speed', '6', '--sway-deg', '10']) == 0
    info = json.loads((output / 'simulation.json').read_text())
    assert info['rolling_shutter'] is True
    assert '6 m/s' in info['description'] and 'sway 10 deg' in info['description']
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(output / 'bag') as reader:
        connection = next(c for c in reader.connections if c.topic == '/points')
        _, _, data = next(reader.messages(connections=[connection]))
        cloud = cloud_to_xyz(typestore.deserialize_cdr(data, connection.msgtype), extra=('t',))
    assert cloud.extra['t'].dtype == np.uint32 and cloud.extra['t'].max() < 100_000_000
    # The options belong to the street.
    turntable = ['--scene', 'turntable', '--frames', '1', '--output', str(tmp_path / 't')]
    assert main([*turntable, '--rolling-shutter', '--no-progress']) == 1
    assert 'street' in capsys.readouterr().err
