"""A simulated sequence with dropped and corrupted frames: the predicted trajectory keeps going.

A sensor moves through the synthetic room of ``icp_double`` along a smooth curve (about 0.2 m and
2 degrees per frame at 10 Hz); every frame samples the room's surfaces afresh, with 5 mm
noise. 10 % of the frames are replaced, half by garbage (points far from anything: an invalid
registration) and half by empty clouds (refused by ``prepare``). The tracker that predicts
invalid frames with the motion prior is compared with the one that holds the pose
(``predict_on_invalid=False``, the behaviour before prediction). The simulator's turntable and
street are not used here: the point-to-point ICP double drifts on them even without a bad frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from icp_double import make_transform, scene_in_sensor, synthetic_scene
from prior_icp_double import PriorIcpRegistrar

from ropnet_core.errors import InputError
from ropnet_ros.odometry import FrameTracker, TrackerConfig, TrackStatus, scale_motion
from ropnet_ros.trajectory import Trajectory, absolute_trajectory_error

NUM_FRAMES = 40
BAD_FRACTION = 0.1
FRAME_NS = 100_000_000
SPEED_M = 0.2
"""Mean forward motion per frame (m)."""
NUM_POINTS = 8000


@dataclass(frozen=True)
class Frame:
    index: int
    stamp_ns: int
    points: np.ndarray
    T_world_sensor: np.ndarray


def simulated_frames(seed: int = 0) -> list[Frame]:
    """The sensor on a smooth curve through the room, a fresh sample of it per frame."""
    rng = np.random.default_rng(seed)
    pose = make_transform((0, 0, 0), (-2.5, -1.0, 0.0))
    frames = []
    for k in range(NUM_FRAMES):
        if k:
            yaw = 2.0 + 1.0 * np.sin(k / 6.0)
            speed = SPEED_M * (1.0 + 0.15 * np.cos(k / 5.0))
            pose = pose @ make_transform((0, 0, yaw), (speed, 0, 0))
        points = scene_in_sensor(synthetic_scene(NUM_POINTS, seed=seed * 1000 + k), pose)
        points = points + rng.normal(0.0, 0.005, points.shape)
        frames.append(Frame(k, k * FRAME_NS, points, pose.copy()))
    return frames


def corrupted_sequence(seed: int = 0) -> tuple[list[Frame], list[int], list[int]]:
    """The frames and ``BAD_FRACTION`` of their indices (never the first two) to replace:
    (frames, garbage indices, empty indices)."""
    frames = simulated_frames(seed)
    rng = np.random.default_rng(seed)
    bad = np.sort(rng.choice(np.arange(2, NUM_FRAMES), int(BAD_FRACTION * NUM_FRAMES), False))
    return frames, [int(i) for i in bad[::2]], [int(i) for i in bad[1::2]]


def run(frames: list[Frame], garbage: list[int], empty: list[int], config: TrackerConfig) -> tuple:
    """Track the corrupted sequence; returns (estimate, ground truth, statuses)."""
    rng = np.random.default_rng(1)
    tracker = FrameTracker(PriorIcpRegistrar(), config)
    stamps, poses, truth, statuses = [], [], [], []
    for frame in frames:
        points = frame.points
        if frame.index in garbage:
            points = rng.uniform(-20.0, 20.0, (2000, 3)) + 100.0
        elif frame.index in empty:
            points = np.zeros((0, 3))
        try:
            result = tracker.process(points, frame.stamp_ns)
        except InputError:
            statuses.append('refused')
            continue
        statuses.append(result.status.value)
        stamps.append(frame.stamp_ns)
        poses.append(result.T_odom_current)
        truth.append(frame.T_world_sensor)
    stamps_ns = np.array(stamps, dtype=np.int64)
    return Trajectory(stamps_ns, np.array(poses)), Trajectory(stamps_ns, np.array(truth)), statuses


@pytest.fixture(scope='module')
def sequence() -> tuple[list, list[int], list[int]]:
    return corrupted_sequence()


@pytest.mark.slow
def test_prediction_keeps_the_trajectory_going(sequence: tuple) -> None:
    frames, garbage, empty = sequence
    predicted, truth, statuses = run(frames, garbage, empty, TrackerConfig())
    held, truth_held, held_statuses = run(
        frames, garbage, empty, TrackerConfig(predict_on_invalid=False)
    )
    assert [statuses[i] for i in garbage] == ['predicted'] * len(garbage)
    assert [statuses[i] for i in empty] == ['refused'] * len(empty)
    assert [held_statuses[i] for i in garbage] == ['invalid'] * len(garbage)
    ate_predicted = absolute_trajectory_error(predicted, truth).stats.rmse
    ate_held = absolute_trajectory_error(held, truth_held).stats.rmse
    print(f'ATE rmse: predicted {ate_predicted * 1e3:.2f} mm, held {ate_held * 1e3:.2f} mm')
    assert ate_predicted <= 0.5 * ate_held, (ate_predicted, ate_held)


def test_predicted_pose_moves_at_the_last_velocity(sequence: tuple) -> None:
    frames = sequence[0]
    tracker = FrameTracker(PriorIcpRegistrar())
    results = []
    for frame in frames[:6]:
        points = frame.points + 100.0 if frame.index == 4 else frame.points
        results.append(tracker.process(points, frame.stamp_ns))
    assert results[4].status is TrackStatus.PREDICTED and results[4].predicted_in_row == 1
    assert tracker.num_predicted == 1 and tracker.num_predicted_in_row == 0
    # The first prediction is the last motion again; the next frame registers onto frame 3
    # from the prediction of it, at the speed decayed once (``prediction_decay``, 0.5).
    last_motion = np.linalg.inv(results[2].T_odom_current) @ results[3].T_odom_current
    np.testing.assert_allclose(
        results[4].T_odom_current, results[3].T_odom_current @ last_motion, atol=1e-12
    )
    np.testing.assert_allclose(results[4].T_prev_current, last_motion, atol=1e-12)
    np.testing.assert_allclose(
        tracker.registrar.initials[-1], last_motion @ scale_motion(last_motion, 0.5), atol=1e-9
    )
    assert results[5].status is TrackStatus.OK and results[5].dt_s == pytest.approx(0.2)
    truth = [f.T_world_sensor for f in frames[:6]]
    error = np.linalg.inv(np.linalg.inv(truth[0]) @ truth[5]) @ results[5].T_odom_current
    assert np.linalg.norm(error[:3, 3]) < 0.01
