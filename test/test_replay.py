"""``ropnet-replay``: bag in, the node's outputs, trajectory, summary and accuracy out."""

from __future__ import annotations

import json
import sqlite3
import sys
from pathlib import Path

import numpy as np
import pytest
from icp_double import IcpRegistrar, Registration
from rosbags.rosbag2 import Reader, ReaderError, Writer
from rosbags.typesys import Stores, get_typestore

import ropnet_ros.replay as replay_module
from ropnet_core.errors import DatasetError, InputError
from ropnet_ros.errors import ParameterError
from ropnet_ros.messages import (
    make_header,
    make_transform_stamped,
    rosbags_message_types,
    stamp_to_ns,
)
from ropnet_ros.odometry import scale_motion
from ropnet_ros.pointcloud2 import cloud_to_xyz
from ropnet_ros.replay import load_parameters, main, replay
from ropnet_ros.scenes import DepthCamera, SpinningLidar, street_scenario, turntable_scenario
from ropnet_ros.simulate import SimulatedFrame, simulate_frames, write_simulation
from ropnet_ros.trajectory import read_tum

NUM_FRAMES = 6
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
TYPES = rosbags_message_types(TYPESTORE)


class OracleRegistrar:
    """Knows every frame's true pose: returns the exact relative motion (tests the plumbing)."""

    def __init__(self, frames: list[SimulatedFrame], invalid_frames: tuple[int, ...] = ()) -> None:
        self.poses = {f.points.tobytes(): f.T_world_sensor for f in frames}
        self.invalid = {f.points.tobytes() for f in frames if f.index in invalid_frames}
        self.prepared = 0

    def prepare(self, cloud: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        key = np.ascontiguousarray(cloud, dtype=np.float32).tobytes()
        self.prepared += 1
        return np.asarray(cloud), self.poses[key], key in self.invalid

    def register(
        self, source: tuple, target: tuple, initial: np.ndarray | None = None
    ) -> Registration:
        points, T_world_source, invalid = source
        T_world_target = target[1]
        count = len(points)
        return Registration(
            T_target_source=np.linalg.inv(T_world_target) @ T_world_source,
            overlap_score=np.linspace(0, 1, count, dtype=np.float32),
            representative_idx=np.arange(min(count, 5)),
            fitness=0.1 if invalid else 0.9,
            inlier_rmse=0.001,
            valid=not invalid,
            reason='scripted failure' if invalid else '',
        )


@pytest.fixture(scope='module')
def simulated(tmp_path_factory) -> tuple[Path, list[SimulatedFrame]]:
    """A small turntable run: bag/, ground_truth.tum, and the frames it holds."""
    scenario = turntable_scenario(3, DepthCamera(width=48, height=36))
    root = tmp_path_factory.mktemp('sim')
    write_simulation(root / 'run', num_frames=NUM_FRAMES, seed=3, scenario=scenario)
    return root / 'run', list(simulate_frames(scenario, NUM_FRAMES, seed=3))


def _read_bag(path: Path) -> dict[str, list[tuple[int, object]]]:
    messages: dict[str, list[tuple[int, object]]] = {}
    with Reader(path) as reader:
        for connection, timestamp, data in reader.messages():
            msg = TYPESTORE.deserialize_cdr(data, connection.msgtype)
            messages.setdefault(connection.topic, []).append((timestamp, msg))
    return messages


def _write_bag(
    path: Path,
    frames: list[SimulatedFrame],
    topics: tuple[str, ...] = ('/points',),
    tf_truth: bool = False,
    storage: str = 'sqlite3',
) -> Path:
    from rosbags.rosbag2 import StoragePlugin

    from ropnet_ros.pointcloud2 import to_ros_msg

    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        clouds = [
            writer.add_connection(t, 'sensor_msgs/msg/PointCloud2', typestore=TYPESTORE)
            for t in topics
        ]
        tf = writer.add_connection('/tf', 'tf2_msgs/msg/TFMessage', typestore=TYPESTORE)
        for frame in frames:
            stamp = TYPES.Time(sec=frame.stamp_ns // 10**9, nanosec=frame.stamp_ns % 10**9)
            cloud = np.zeros(len(frame.points), dtype=[(n, np.float32) for n in 'xyz'])
            cloud['x'], cloud['y'], cloud['z'] = frame.points.T
            msg = to_ros_msg(
                cloud, make_header(TYPES, stamp, 'lidar'), TYPES.PointCloud2, TYPES.PointField
            )
            for connection in clouds:
                writer.write(
                    connection,
                    frame.stamp_ns,
                    TYPESTORE.serialize_cdr(msg, 'sensor_msgs/msg/PointCloud2'),
                )
            if tf_truth:
                transforms = [
                    make_transform_stamped(
                        frame.T_world_sensor, make_header(TYPES, stamp, 'map'), 'lidar', TYPES
                    ),
                    make_transform_stamped(
                        np.eye(4), make_header(TYPES, stamp, 'map'), 'other', TYPES
                    ),
                ]
                message = TYPESTORE.types['tf2_msgs/msg/TFMessage'](transforms=transforms)
                writer.write(
                    tf, frame.stamp_ns, TYPESTORE.serialize_cdr(message, 'tf2_msgs/msg/TFMessage')
                )
    return path


# Library ----------------------------------------------------------------------------------------


def test_oracle_replay_writes_the_node_outputs_and_zero_error(simulated, tmp_path):
    run, frames = simulated
    registrar = OracleRegistrar(frames)
    summary = replay(run / 'bag', tmp_path / 'out', registrar=registrar)
    out = tmp_path / 'out'
    assert summary.topic == '/points' and summary.storage == 'sqlite3'
    assert (summary.messages, summary.frames, summary.registered, summary.invalid) == (
        NUM_FRAMES,
        NUM_FRAMES,
        NUM_FRAMES - 1,
        0,
    )
    # Offline never drops frames; each frame is prepared once.
    assert registrar.prepared == NUM_FRAMES
    truth = summary.ground_truth
    assert truth['source'] == 'topic /ground_truth' and truth['matched_frames'] == NUM_FRAMES
    assert truth['ate_m']['rmse'] < 1e-6
    assert truth['rpe_translation_m']['max'] < 1e-6 and truth['rpe_rotation_deg']['max'] < 1e-4

    stamps = [f.stamp_ns for f in frames]
    bag = _read_bag(out / 'bag')
    assert set(bag) == {
        '/register_node/relative_transform',
        '/register_node/odometry',
        '/tf',
        '/register_node/overlap_cloud',
    }
    assert [t for t, _ in bag['/register_node/odometry']] == stamps
    assert [stamp_to_ns(m.header.stamp) for _, m in bag['/register_node/odometry']] == stamps
    assert [t for t, _ in bag['/register_node/relative_transform']] == stamps[1:]
    assert len(bag['/tf']) == NUM_FRAMES and len(bag['/register_node/overlap_cloud']) == 5
    odometry = bag['/register_node/odometry'][-1][1]
    assert (odometry.header.frame_id, odometry.child_frame_id) == ('odom', 'sensor')
    expected = np.linalg.inv(frames[0].T_world_sensor) @ frames[-1].T_world_sensor
    position = odometry.pose.pose.position
    np.testing.assert_allclose([position.x, position.y, position.z], expected[:3, 3], atol=1e-9)
    relative = bag['/register_node/relative_transform'][0][1]
    step = np.linalg.inv(frames[0].T_world_sensor) @ frames[1].T_world_sensor
    translation = relative.transform.translation
    np.testing.assert_allclose(
        [translation.x, translation.y, translation.z], step[:3, 3], atol=1e-9
    )
    tf = bag['/tf'][0][1].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ('odom', 'sensor')
    overlap = bag['/register_node/overlap_cloud'][0][1]
    assert [f.name for f in overlap.fields][:4] == ['x', 'y', 'z', 'overlap']
    np.testing.assert_array_equal(cloud_to_xyz(overlap, dtype=np.float32).points, frames[1].points)

    trajectory = read_tum(out / 'trajectory.tum')
    np.testing.assert_array_equal(trajectory.stamps_ns, stamps)
    np.testing.assert_allclose(trajectory.poses[-1], expected, atol=1e-8)
    written = json.loads((out / 'summary.json').read_text())
    assert written['frames'] == NUM_FRAMES and written['invalid'] == 0
    assert written['latency_s']['median'] > 0
    assert written['latency_s']['p95'] >= written['latency_s']['median']
    for name in ('trajectory.png', 'errors.png'):
        assert (out / name).read_bytes().startswith(b'\x89PNG')
    rows = (out / 'errors.csv').read_text().splitlines()
    assert rows[0].startswith('stamp_ns,ate_m') and len(rows) == NUM_FRAMES + 1
    assert load_parameters(out / 'parameters.yaml').values == load_parameters(None).values


def test_invalid_registrations_are_predicted_and_the_next_frame_registers(simulated, tmp_path):
    run, frames = simulated
    summary = replay(
        run / 'bag', tmp_path / 'out', registrar=OracleRegistrar(frames, invalid_frames=(2, 3))
    )
    assert (summary.frames, summary.registered, summary.invalid) == (NUM_FRAMES, 3, 2)
    assert summary.predicted == 2
    bag = _read_bag(tmp_path / 'out' / 'bag')
    # Predicted frames publish odometry (and TF), not a relative transform.
    assert len(bag['/register_node/odometry']) == NUM_FRAMES
    assert len(bag['/register_node/relative_transform']) == 3
    # Invalid registrations still carry an overlap score: their clouds are written.
    assert len(bag['/register_node/overlap_cloud']) == NUM_FRAMES - 1
    trajectory = read_tum(tmp_path / 'out' / 'trajectory.tum')
    assert len(trajectory) == NUM_FRAMES
    # Frame 2 moves on at the last velocity, frame 3 at half of it (prediction_decay).
    last = np.linalg.inv(trajectory.poses[0]) @ trajectory.poses[1]
    np.testing.assert_allclose(trajectory.poses[2], trajectory.poses[1] @ last, atol=1e-6)
    np.testing.assert_allclose(
        trajectory.poses[3], trajectory.poses[2] @ scale_motion(last, 0.5), atol=1e-6
    )
    # Frame 4 registers onto frame 1, the last good one: back on the true trajectory.
    truth = [np.linalg.inv(frames[0].T_world_sensor) @ f.T_world_sensor for f in frames]
    np.testing.assert_allclose(trajectory.poses[4], truth[4], atol=1e-5)


def test_icp_replay_of_a_street_tracks_the_motion(tmp_path):
    scenario = street_scenario(1, 0.5, SpinningLidar(num_beams=16, num_azimuths=360))
    write_simulation(tmp_path / 'run', num_frames=5, seed=1, scenario=scenario, storage='mcap')
    summary = replay(
        tmp_path / 'run' / 'bag',
        tmp_path / 'out',
        registrar=IcpRegistrar(max_distance_m=1.0, iterations=40),
    )
    assert summary.storage == 'mcap' and summary.registered == 4
    assert next((tmp_path / 'out' / 'bag').glob('*.mcap')).stat().st_size > 0
    truth = summary.ground_truth
    # The sensor moves 0.3 m and turns about 0.7 deg per frame (the identity's errors); ICP
    # recovers most of both.
    assert truth['rpe_translation_m']['rmse'] < 0.15
    assert truth['rpe_rotation_deg']['rmse'] < 0.4


def test_parameters_file_changes_frames_and_topics(simulated, tmp_path):
    run, frames = simulated
    params = tmp_path / 'params.yaml'
    params.write_text(
        '/**:\n  ros__parameters:\n    odom_frame: map\n    base_frame: base\n'
        '    publish_tf: false\n    publish_overlap_cloud: false\n'
        '    tracking:\n      max_invalid_in_row: 2\n'
    )
    summary = replay(
        run / 'bag',
        tmp_path / 'out',
        registrar=OracleRegistrar(frames),
        parameters=params,
        storage='mcap',
    )
    assert summary.parameters['odom_frame'] == 'map'
    assert summary.parameters['tracking.max_invalid_in_row'] == 2
    bag = _read_bag(tmp_path / 'out' / 'bag')
    assert '/tf' not in bag and '/register_node/overlap_cloud' not in bag
    odometry = bag['/register_node/odometry'][0][1]
    assert (odometry.header.frame_id, odometry.child_frame_id) == ('map', 'base')


def test_load_parameters_accepts_node_files_and_mappings(tmp_path):
    nested = {'register_node': {'ros__parameters': {'registration': {'num_points': 512}}}}
    assert load_parameters(nested).num_points == 512
    assert load_parameters({'registration.num_points': 256}).num_points == 256
    assert load_parameters({'registration': {'min_fitness': 0.5}}).min_fitness == 0.5
    with pytest.raises(ParameterError, match='unknown parameters'):
        load_parameters({'registration': {'voxel': 1.0}})
    with pytest.raises(ParameterError, match='num_points must be >='):
        load_parameters({'registration.num_points': 2})
    with pytest.raises(InputError, match='no ros__parameters for register_node'):
        load_parameters({'other_node': {'ros__parameters': {}}})
    bad = tmp_path / 'bad.yaml'
    bad.write_text('register_node: [unclosed\n')
    with pytest.raises(DatasetError, match='cannot read the parameter file'):
        load_parameters(bad)


def test_ground_truth_from_a_tum_file_or_a_tf_topic(simulated, tmp_path):
    run, frames = simulated
    summary = replay(
        run / 'bag',
        tmp_path / 'a',
        registrar=OracleRegistrar(frames),
        ground_truth=run / 'ground_truth.tum',
    )
    assert summary.ground_truth['source'].startswith('file ')
    assert summary.ground_truth['ate_m']['rmse'] < 1e-6

    bag = _write_bag(tmp_path / 'tf_bag', frames, tf_truth=True)
    summary = replay(
        bag, tmp_path / 'b', registrar=OracleRegistrar(frames), ground_truth_topic='/tf'
    )
    assert summary.ground_truth['source'] == 'topic /tf'
    assert summary.ground_truth['matched_frames'] == NUM_FRAMES
    assert summary.ground_truth['rpe_rotation_deg']['max'] < 1e-4
    with pytest.raises(InputError, match='holds no pose of frame'):
        replay(
            bag,
            tmp_path / 'c',
            registrar=OracleRegistrar(frames),
            ground_truth_topic='/tf',
            ground_truth_frame='missing',
        )
    with pytest.raises(InputError, match='not both'):
        replay(
            bag,
            tmp_path / 'c',
            registrar=OracleRegistrar(frames),
            ground_truth=run / 'ground_truth.tum',
            ground_truth_topic='/tf',
        )
    # Without ground truth there is no accuracy, but still a trajectory plot.
    summary = replay(bag, tmp_path / 'd', registrar=OracleRegistrar(frames))
    assert summary.ground_truth is None
    assert (tmp_path / 'd' / 'trajectory.png').exists()
    assert not (tmp_path / 'd' / 'errors.png').exists()


def test_topic_choice_and_clear_errors(simulated, tmp_path):
    _, frames = simulated
    bag = _write_bag(tmp_path / 'two', frames[:3], topics=('/front', '/rear'))
    with pytest.raises(InputError, match=r"several .* --topic: \['/front', '/rear'\]"):
        replay(bag, tmp_path / 'out', registrar=OracleRegistrar(frames))
    with pytest.raises(InputError, match=r"'/side' is not a .*\['/front', '/rear'\]"):
        replay(bag, tmp_path / 'out', registrar=OracleRegistrar(frames), topic='/side')
    assert not (tmp_path / 'out').exists()
    summary = replay(bag, tmp_path / 'out', registrar=OracleRegistrar(frames), topic='/rear')
    assert summary.frames == 3
    empty = _write_bag(tmp_path / 'empty', frames[:2], topics=())
    with pytest.raises(
        InputError,
        match=r'no sensor_msgs/msg/PointCloud2 topic; topics: '
        r"\['/tf \(tf2_msgs/msg/TFMessage\)'\]",
    ):
        replay(empty, tmp_path / 'out2', registrar=OracleRegistrar(frames))
    with pytest.raises(DatasetError, match='does not exist'):
        replay(tmp_path / 'missing', tmp_path / 'out3', registrar=OracleRegistrar(frames))
    with pytest.raises(InputError, match='storage must be one of'):
        replay(bag, tmp_path / 'out4', registrar=OracleRegistrar(frames), storage='bag')


def test_existing_output_is_refused_unless_overwrite_and_the_input_is_never_replaced(
    simulated, tmp_path
):
    run, frames = simulated
    out = tmp_path / 'out'
    replay(run / 'bag', out, registrar=OracleRegistrar(frames))
    with pytest.raises(DatasetError, match='exists; pass --overwrite'):
        replay(run / 'bag', out, registrar=OracleRegistrar(frames))
    (out / 'keep.txt').write_text('mine')
    summary = replay(run / 'bag', out, registrar=OracleRegistrar(frames), overwrite=True)
    assert summary.frames == NUM_FRAMES and (out / 'keep.txt').read_text() == 'mine'
    with pytest.raises(InputError, match='would hold or replace the input'):
        replay(run / 'bag', run, registrar=OracleRegistrar(frames), overwrite=True)
    assert (run / 'bag' / 'metadata.yaml').exists()


def test_malformed_messages_are_skipped_and_counted(simulated, tmp_path):
    _, frames = simulated
    bag = _write_bag(tmp_path / 'bag', frames)
    database = next(bag.glob('*.db3'))
    with sqlite3.connect(database) as connection:
        connection.execute('UPDATE messages SET data = ? WHERE id = 3', (b'\x00\x01\x00\x00bad',))
    summary = replay(bag, tmp_path / 'out', registrar=OracleRegistrar(frames))
    assert (summary.messages, summary.malformed, summary.frames) == (NUM_FRAMES, 1, NUM_FRAMES - 1)


def test_truncated_bag_gives_a_clear_error_and_writes_nothing(simulated, tmp_path, capsys):
    _, frames = simulated
    bag = _write_bag(tmp_path / 'bag', frames, storage='mcap')
    data_file = next(bag.glob('*.mcap'))
    data_file.write_bytes(data_file.read_bytes()[: data_file.stat().st_size // 2])
    with pytest.raises(DatasetError, match='cannot open the bag'):
        replay(bag, tmp_path / 'out', registrar=OracleRegistrar(frames))
    assert main([str(bag), '--output', str(tmp_path / 'out'), '--no-progress']) == 1
    assert 'cannot open the bag' in capsys.readouterr().err
    assert not (tmp_path / 'out').exists()


def test_damage_half_way_keeps_what_was_written_valid(simulated, tmp_path, monkeypatch):
    run, frames = simulated
    original = Reader.messages

    def failing(self, *args, **kwargs):
        for count, item in enumerate(original(self, *args, **kwargs)):
            if count == 3 and item[0].topic == '/points':
                raise ReaderError('simulated damage')
            yield item

    monkeypatch.setattr(Reader, 'messages', failing)
    with pytest.raises(DatasetError, match='damaged.*the 3 frames read before were written'):
        replay(
            run / 'bag',
            tmp_path / 'out',
            registrar=OracleRegistrar(frames),
            ground_truth=run / 'ground_truth.tum',
        )
    monkeypatch.undo()
    bag = _read_bag(tmp_path / 'out' / 'bag')
    assert len(bag['/register_node/odometry']) == 3
    assert len(read_tum(tmp_path / 'out' / 'trajectory.tum')) == 3
    summary = json.loads((tmp_path / 'out' / 'summary.json').read_text())
    assert summary['frames'] == 3 and 'simulated damage' in summary['error']
    assert summary['ground_truth']['matched_frames'] == 3


def test_ctrl_c_stops_early_with_complete_outputs(simulated, tmp_path, monkeypatch, capsys):
    run, frames = simulated

    class InterruptedRegistrar(OracleRegistrar):
        def prepare(self, cloud: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
            if self.prepared == 4:
                raise KeyboardInterrupt
            return super().prepare(cloud)

    monkeypatch.setattr(
        replay_module, 'default_registrar', lambda settings: InterruptedRegistrar(frames)
    )
    assert main([str(run / 'bag'), '--output', str(tmp_path / 'out'), '--no-progress']) == 130
    assert '4 frames' in capsys.readouterr().out
    summary = json.loads((tmp_path / 'out' / 'summary.json').read_text())
    assert summary['interrupted'] and summary['frames'] == 4
    assert len(_read_bag(tmp_path / 'out' / 'bag')['/register_node/odometry']) == 4
    assert summary['ground_truth']['matched_frames'] == 4


# CLI ------------------------------------------------------------------------------------------


def test_cli_replays_with_progress_and_reports(simulated, tmp_path, monkeypatch, capsys):
    run, frames = simulated
    monkeypatch.setattr(
        replay_module, 'default_registrar', lambda settings: OracleRegistrar(frames)
    )
    out = tmp_path / 'out'
    assert (
        main(
            [
                str(run / 'bag'),
                '--output',
                str(out),
                '--ground-truth',
                str(run / 'ground_truth.tum'),
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    assert f'{NUM_FRAMES} frames ({NUM_FRAMES - 1} registered' in captured.out
    assert 'ATE rmse' in captured.out
    # stderr is captured, not a terminal: no progress bar.
    assert 'frame/s' not in captured.err
    monkeypatch.setattr(sys.stderr, 'isatty', lambda: True)
    assert main([str(run / 'bag'), '--output', str(out), '--overwrite']) == 0
    captured = capsys.readouterr()
    assert 'frame/s' in captured.err and f'{NUM_FRAMES}/{NUM_FRAMES}' in captured.err
    assert main([str(run / 'bag'), '--output', str(out), '--no-progress']) == 1
    assert 'exists; pass --overwrite' in capsys.readouterr().err
    bad_params = tmp_path / 'params.yaml'
    bad_params.write_text('register_node:\n  ros__parameters:\n    publish_tf: 3\n')
    assert (
        main(
            [
                str(run / 'bag'),
                '--output',
                str(tmp_path / 'o2'),
                '--params',
                str(bad_params),
                '--no-progress',
            ]
        )
        == 1
    )
    assert 'publish_tf must be a bool' in capsys.readouterr().err
