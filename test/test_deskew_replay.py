"""End to end: a simulated rolling-shutter LiDAR replayed with and without deskewing, a ROS 1 bag
and a sensor-to-base extrinsic through ``ropnet-replay`` (registrar doubles, no network)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from scipy.spatial import cKDTree

from ropnet_core.errors import InputError
from ropnet_core.refine import point_to_plane_icp
from ropnet_ros.messages import rosbags_message_types
from ropnet_ros.odometry import parse_extrinsic
from ropnet_ros.pointcloud2 import to_ros_msg
from ropnet_ros.replay import main, replay
from ropnet_ros.scenes import (
    SpinningLidar,
    cast_rays,
    make_scenario,
    scan_sweep,
    street_scenario,
)
from ropnet_ros.simulate import simulate_frames, write_simulation
from ropnet_ros.trajectory import read_tum


class PlaneIcpRegistrar:
    """Point-to-plane ICP (``ropnet_core.refine``) from the motion prior, PCA normals: a LiDAR
    registrar without the network, accurate enough that the skew is what limits it."""

    def __init__(self, max_corr_dist_m: float = 1.0, neighbours: int = 12) -> None:
        self.max_corr_dist_m = max_corr_dist_m
        self.neighbours = neighbours

    def prepare(self, cloud: np.ndarray) -> tuple[np.ndarray, cKDTree, np.ndarray]:
        points = np.asarray(cloud, dtype=np.float64)[:, :3]
        tree = cKDTree(points)
        _, idx = tree.query(points, k=self.neighbours)
        centred = points[idx] - points[idx].mean(axis=1, keepdims=True)
        _, vectors = np.linalg.eigh(np.einsum('nki,nkj->nij', centred, centred))
        return points, tree, vectors[:, :, 0]

    def register(self, source: tuple, target: tuple, initial: np.ndarray | None = None):
        from icp_double import Registration

        result = point_to_plane_icp(
            source[0],
            target[0],
            target[2],
            np.eye(4) if initial is None else initial,
            max_corr_dist=self.max_corr_dist_m,
            fitness_dist=0.2,
            max_iters=30,
            target_tree=target[1],
        )
        return Registration(
            T_target_source=result.T_target_source,
            overlap_score=np.ones(len(source[0]), np.float32),
            representative_idx=np.arange(8),
            fitness=float(result.fitness),
            inlier_rmse=float(result.inlier_rmse),
        )


LIDAR = SpinningLidar(num_beams=16, num_azimuths=360, dropout=0.0)


def test_rolling_shutter_sweep_times_and_poses() -> None:
    scenario = street_scenario(0, 1.0, LIDAR, speed_m_s=10.0)
    points, times = scan_sweep(
        scenario.scene, LIDAR, scenario.pose_at, 0.2, 0.1, np.random.default_rng(0), noise=False
    )
    assert points.dtype == np.float32 and points.shape == (times.shape[0], 3)
    assert times.min() == 0.0 and times.max() < 0.1 and np.all(np.diff(times) >= 0)
    # Every point is a surface point seen from the pose of its own instant.
    for time_s in (times[0], times[len(times) // 2], times[-1]):
        rows = times == time_s
        T = scenario.pose_at(0.2 + time_s)
        world = points[rows] @ T[:3, :3].T + T[:3, 3]
        directions = world - T[:3, 3]
        ranges = np.linalg.norm(directions, axis=1)
        hits = cast_rays(scenario.scene, T[:3, 3], directions / ranges[:, None], 100.0)
        np.testing.assert_allclose(hits, ranges, atol=1e-3)


def test_rolling_shutter_bag_has_an_ouster_t_field(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Reader

    from ropnet_ros.pointcloud2 import cloud_to_structured

    scenario = make_scenario('street', 0, 0.2, rolling_shutter=True)
    scenario = dataclasses.replace(scenario, sensor=LIDAR)
    write_simulation(tmp_path / 'run', num_frames=2, scenario=scenario)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(tmp_path / 'run' / 'bag') as reader:
        connection = next(c for c in reader.connections if c.topic == '/points')
        _, _, data = next(reader.messages(connections=[connection]))
        cloud = cloud_to_structured(typestore.deserialize_cdr(data, connection.msgtype))
    assert cloud.dtype.names == ('x', 'y', 'z', 't') and cloud['t'].dtype == np.uint32
    assert 0 <= cloud['t'].min() and cloud['t'].max() < 100_000_000
    info = json.loads((tmp_path / 'run' / 'simulation.json').read_text())
    assert info['rolling_shutter'] is True
    with pytest.raises(InputError, match='street'):
        make_scenario('turntable', rolling_shutter=True)


@pytest.mark.slow
def test_deskewing_a_swaying_rolling_shutter_lidar_lowers_the_errors(tmp_path: Path) -> None:
    scenario = make_scenario('street', 1, 3.0, rolling_shutter=True, speed_m_s=5.0, sway_deg=30.0)
    scenario = dataclasses.replace(scenario, sensor=LIDAR)
    write_simulation(tmp_path / 'run', num_frames=31, seed=1, scenario=scenario)
    errors = {}
    for deskew in (False, True):
        summary = replay(
            tmp_path / 'run' / 'bag',
            tmp_path / f'out_{deskew}',
            registrar=PlaneIcpRegistrar(),
            deskew=deskew,
        )
        assert summary.registered == 30
        assert summary.deskewed == (29 if deskew else 0)
        assert summary.time_field == ('t (ns, relative)' if deskew else '')
        truth = summary.ground_truth
        errors[deskew] = (
            truth['ate_m']['rmse'],
            truth['rpe_rotation_deg']['rmse'],
            truth['rpe_translation_m']['max'],
        )
        print(
            f'deskew {deskew}: ATE rmse, RPE rotation rmse, RPE translation max {errors[deskew]}'
        )
    # Measured: ATE 0.31 -> 0.22 m, RPE 0.25 -> 0.15 deg. Deskewing with the last motion alone
    # oscillated here (RPE up to 0.38 m); the mean of the last two stays stable.
    assert errors[True][0] < 0.85 * errors[False][0], errors
    assert errors[True][1] < 0.8 * errors[False][1], errors
    assert errors[True][2] < 0.1, errors


def test_sensor_to_base_on_the_command_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from test_replay import OracleRegistrar

    import ropnet_ros.replay as replay_module

    scenario = street_scenario(2, 0.4, LIDAR)
    write_simulation(tmp_path / 'run', num_frames=4, seed=2, scenario=scenario)
    frames = list(simulate_frames(scenario, 4, seed=2))
    text = '0.3 0.0 1.6 0.0 0.1 0.2'
    X = parse_extrinsic(text)
    monkeypatch.setattr(replay_module, 'default_registrar', lambda s: OracleRegistrar(frames))
    arguments = [str(tmp_path / 'run' / 'bag'), '--output', str(tmp_path / 'out')]
    assert main([*arguments, '--no-progress', '--sensor-to-base', text]) == 0
    summary = json.loads((tmp_path / 'out' / 'summary.json').read_text())
    assert summary['base_frame'] == 'base_link'
    np.testing.assert_allclose(summary['sensor_to_base'], X, atol=1e-12)
    trajectory = read_tum(tmp_path / 'out' / 'trajectory.tum')
    T0 = frames[0].T_world_sensor
    for pose, frame in zip(trajectory.poses, frames, strict=True):
        expected = X @ np.linalg.inv(T0) @ frame.T_world_sensor @ np.linalg.inv(X)
        np.testing.assert_allclose(pose, expected, atol=1e-5)
    # The (sensor) ground truth is compared as the base's: exact.
    assert summary['ground_truth']['ate_m']['rmse'] < 1e-4


def test_ros1_bag_replays(tmp_path: Path) -> None:
    from icp_double import IcpRegistrar
    from rosbags.rosbag1 import Writer

    from ropnet_ros.scenes import DepthCamera, turntable_scenario

    scenario = turntable_scenario(3, DepthCamera(width=48, height=36))
    frames = list(simulate_frames(scenario, 4, seed=3))
    typestore = get_typestore(Stores.ROS1_NOETIC)
    types = rosbags_message_types(typestore)
    bag = tmp_path / 'clouds.bag'
    msgtype = 'sensor_msgs/msg/PointCloud2'
    with Writer(bag) as writer:
        connection = writer.add_connection('/camera/points', msgtype, typestore=typestore)
        for seq, frame in enumerate(frames):
            sec, nanosec = divmod(frame.stamp_ns, 10**9)
            header = types.Header(
                seq=seq, stamp=types.Time(sec=sec, nanosec=nanosec), frame_id='camera'
            )
            cloud = np.zeros(len(frame.points), dtype=[(n, np.float32) for n in 'xyz'])
            cloud['x'], cloud['y'], cloud['z'] = frame.points.T
            msg = to_ros_msg(cloud, header, types.PointCloud2, types.PointField)
            writer.write(connection, frame.stamp_ns, typestore.serialize_ros1(msg, msgtype))
    summary = replay(bag, tmp_path / 'out', registrar=IcpRegistrar(max_distance_m=0.1))
    assert summary.topic == '/camera/points' and summary.storage == 'sqlite3'
    assert summary.frames == 4 and summary.registered == 3 and summary.malformed == 0
    trajectory = read_tum(tmp_path / 'out' / 'trajectory.tum')
    assert [int(s) for s in trajectory.stamps_ns] == [f.stamp_ns for f in frames]
