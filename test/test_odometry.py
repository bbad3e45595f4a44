"""Tests of ropnet_ros.odometry.FrameTracker with an ICP and a scripted registrar."""

from __future__ import annotations

import numpy as np
import pytest
from icp_double import (
    IcpRegistrar,
    Registration,
    ScriptedRegistrar,
    make_transform,
    scene_in_sensor,
    synthetic_scene,
)

from ropnet_core.errors import InputError, RegistrationError
from ropnet_ros.odometry import FrameTracker, TrackerConfig, TrackStatus, scale_motion

SECOND_NS = 1_000_000_000
HOLD = TrackerConfig(predict_on_invalid=False)
"""The tracker that holds the pose on an invalid registration (no prediction)."""


def rotation_error_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    cos = (np.trace(T_a[:3, :3].T @ T_b[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def good(T: np.ndarray | None = None) -> Registration:
    return Registration(
        T_target_source=np.eye(4) if T is None else T,
        overlap_score=np.ones(4, np.float32),
        representative_idx=np.arange(2),
        fitness=0.9,
        inlier_rmse=0.01,
    )


def bad(reason: str = 'fitness too low') -> Registration:
    return Registration(
        T_target_source=make_transform((0, 0, 30), (5, 0, 0)),
        overlap_score=np.zeros(4, np.float32),
        representative_idx=np.arange(2),
        fitness=0.05,
        inlier_rmse=1.0,
        valid=False,
        reason=reason,
    )


def frame(i: int) -> np.ndarray:
    """Distinct (4, 3) clouds so a scripted test can tell frames apart."""
    return np.full((4, 3), float(i))


def test_first_frame_is_reference_with_identity_pose() -> None:
    tracker = FrameTracker(ScriptedRegistrar([]))
    result = tracker.process(frame(0), 5 * SECOND_NS)
    assert result.status is TrackStatus.FIRST
    assert result.registration is None and result.dt_s is None
    np.testing.assert_array_equal(result.T_odom_current, np.eye(4))
    np.testing.assert_array_equal(result.T_prev_current, np.eye(4))
    assert tracker.has_reference


def test_icp_sequence_relative_and_accumulated_pose() -> None:
    scene = synthetic_scene(3000)
    steps = [
        make_transform((0.5, -0.3, 2.0), (0.15, 0.05, 0.0)),
        make_transform((0.0, 0.4, -1.5), (0.12, -0.04, 0.02)),
        make_transform((0.2, 0.0, 1.0), (0.10, 0.08, -0.01)),
        make_transform((-0.3, 0.2, 2.5), (0.14, 0.0, 0.03)),
    ]
    poses = [np.eye(4)]
    for step in steps:
        poses.append(poses[-1] @ step)
    registrar = IcpRegistrar()
    tracker = FrameTracker(registrar)
    results = [
        tracker.process(scene_in_sensor(scene, pose), i * SECOND_NS // 10)
        for i, pose in enumerate(poses)
    ]
    assert [r.status for r in results] == [TrackStatus.FIRST] + [TrackStatus.OK] * 4
    for result, step in zip(results[1:], steps):
        np.testing.assert_allclose(result.T_prev_current[:3, 3], step[:3, 3], atol=5e-3)
        assert rotation_error_deg(result.T_prev_current, step) < 0.1
        assert result.dt_s == pytest.approx(0.1)
        assert result.registration is not None and result.registration.fitness > 0.9
    np.testing.assert_allclose(results[-1].T_odom_current[:3, 3], poses[-1][:3, 3], atol=1e-2)
    assert rotation_error_deg(results[-1].T_odom_current, poses[-1]) < 0.2
    # Each frame was prepared once and reused as the next target.
    assert registrar.prepared_count == len(poses)


def test_registers_current_as_source_to_previous_as_target() -> None:
    step = make_transform((0, 0, 10), (1, 0, 0))
    registrar = ScriptedRegistrar([good(step), good(step)])
    tracker = FrameTracker(registrar)
    for i in range(3):
        result = tracker.process(frame(i), i)
    source, target = registrar.calls[1]
    np.testing.assert_array_equal(source, frame(2))
    np.testing.assert_array_equal(target, frame(1))
    np.testing.assert_allclose(result.T_odom_current, step @ step)
    np.testing.assert_allclose(result.T_prev_current, step)


def test_invalid_registration_keeps_pose_and_reference_then_reinitialises() -> None:
    step = make_transform((0, 0, 5), (0.5, 0, 0))
    registrar = ScriptedRegistrar([good(step), bad(), bad(), bad(), good(step)])
    tracker = FrameTracker(
        registrar, TrackerConfig(max_invalid_in_row=3, predict_on_invalid=False)
    )
    tracker.process(frame(0), 0)
    tracker.process(frame(1), 1)
    first_bad = tracker.process(frame(2), 2)
    assert first_bad.status is TrackStatus.INVALID
    assert first_bad.reason == 'fitness too low' and not first_bad.reinitialised
    np.testing.assert_allclose(first_bad.T_odom_current, step)
    np.testing.assert_array_equal(first_bad.T_prev_current, np.eye(4))
    second_bad = tracker.process(frame(3), 3)
    # The last good frame (1) stays the target while registrations fail.
    np.testing.assert_array_equal(registrar.calls[2][1], frame(1))
    assert second_bad.dt_s == pytest.approx(2e-9)
    third_bad = tracker.process(frame(4), 4)
    assert third_bad.reinitialised
    assert (tracker.num_invalid, tracker.num_invalid_in_row) == (3, 0)
    assert tracker.num_reinitialisations == 1
    after = tracker.process(frame(5), 5)
    assert after.status is TrackStatus.OK
    np.testing.assert_array_equal(registrar.calls[4][1], frame(4))
    np.testing.assert_allclose(after.T_odom_current, step @ step)


def test_invalid_registration_is_predicted_at_decaying_velocity() -> None:
    step = make_transform((0, 0, 4), (0.3, 0.1, 0))
    registrar = ScriptedRegistrar([good(step), bad(), bad(), bad(), good(step)])
    tracker = FrameTracker(registrar, TrackerConfig(max_invalid_in_row=5))
    tracker.process(frame(0), 0)
    tracker.process(frame(1), SECOND_NS)
    poses = [tracker.process(frame(i), i * SECOND_NS) for i in (2, 3)]
    # Full speed for the first prediction, then decayed by 0.5 per predicted frame.
    assert [p.status for p in poses] == [TrackStatus.PREDICTED] * 2
    assert [p.predicted_in_row for p in poses] == [1, 2]
    np.testing.assert_allclose(poses[0].T_odom_current, step @ step, atol=1e-9)
    np.testing.assert_allclose(
        poses[1].T_odom_current, step @ step @ scale_motion(step, 0.5), atol=1e-9
    )
    # T_prev_current is relative to the kept reference (frame 1).
    np.testing.assert_allclose(poses[1].T_prev_current, step @ scale_motion(step, 0.5), atol=1e-9)
    np.testing.assert_array_equal(registrar.calls[-1][1], frame(1))
    # A missed second (an empty frame the registrar refused) counts by its time: 2 s.
    third = tracker.process(frame(5), 5 * SECOND_NS)
    np.testing.assert_allclose(
        third.T_odom_current,
        poses[1].T_odom_current @ scale_motion(step, 2 * 0.25),
        atol=1e-9,
    )
    # The next registration starts from the predicted pose relative to the reference.
    after = tracker.process(frame(6), 6 * SECOND_NS)
    expected_initial = np.linalg.inv(step) @ third.T_odom_current @ scale_motion(step, 0.125)
    np.testing.assert_allclose(registrar.initials[-1], expected_initial, atol=1e-9)
    assert after.status is TrackStatus.OK
    np.testing.assert_allclose(after.T_odom_current, step @ step, atol=1e-12)
    assert (tracker.num_predicted, tracker.num_predicted_in_row, tracker.num_invalid) == (3, 0, 3)


def test_prediction_without_a_motion_is_rest_and_reinitialising_keeps_predicting() -> None:
    step = make_transform((0, 0, 5), (0.5, 0, 0))
    registrar = ScriptedRegistrar([bad(), good(step), bad(), bad(), good(step)])
    tracker = FrameTracker(registrar, TrackerConfig(max_invalid_in_row=2, prediction_decay=1.0))
    tracker.process(frame(0), 0)
    at_rest = tracker.process(frame(1), SECOND_NS)
    assert at_rest.status is TrackStatus.PREDICTED
    np.testing.assert_array_equal(at_rest.T_odom_current, np.eye(4))
    tracker.process(frame(2), 2 * SECOND_NS)  # onto frame 0: ``step`` took two seconds
    first, second = (tracker.process(frame(i), i * SECOND_NS) for i in (3, 4))
    assert second.reinitialised and tracker.num_reinitialisations == 1
    half = scale_motion(step, 0.5)
    np.testing.assert_allclose(second.T_odom_current, step @ half @ half, atol=1e-9)
    # Frame 4 is the reference now, at its predicted pose; the motion prior is kept.
    after = tracker.process(frame(5), 5 * SECOND_NS)
    np.testing.assert_array_equal(registrar.calls[-1][1], frame(4))
    np.testing.assert_allclose(registrar.initials[-1], half, atol=1e-9)
    np.testing.assert_allclose(after.T_odom_current, second.T_odom_current @ step, atol=1e-9)
    assert first.status is TrackStatus.PREDICTED


def test_backwards_stamp_forgets_the_prediction() -> None:
    step = make_transform((0, 0, 5), (0.5, 0, 0))
    registrar = ScriptedRegistrar([good(step), bad(), bad()])
    tracker = FrameTracker(registrar)
    tracker.process(frame(0), 10 * SECOND_NS)
    tracker.process(frame(1), 11 * SECOND_NS)
    tracker.process(frame(2), 12 * SECOND_NS)
    assert tracker.num_predicted_in_row == 1
    reset = tracker.process(frame(3), 5 * SECOND_NS)
    assert reset.status is TrackStatus.RESET and tracker.num_predicted_in_row == 0
    still = tracker.process(frame(4), 6 * SECOND_NS)
    assert still.status is TrackStatus.PREDICTED
    np.testing.assert_allclose(still.T_odom_current, reset.T_odom_current, atol=1e-12)
    with pytest.raises(InputError, match='prediction_decay'):
        TrackerConfig(prediction_decay=1.5)


def test_valid_flag_with_non_rigid_transform_is_invalid() -> None:
    skewed = np.eye(4)
    skewed[0, 1] = 0.5
    not_finite = np.eye(4)
    not_finite[0, 3] = np.nan
    tracker = FrameTracker(ScriptedRegistrar([good(skewed), good(not_finite)]), HOLD)
    tracker.process(frame(0), 0)
    for i in (1, 2):
        result = tracker.process(frame(i), i)
        assert result.status is TrackStatus.INVALID
        assert result.reason == 'transform is not a finite rigid motion'
        np.testing.assert_array_equal(result.T_odom_current, np.eye(4))


def test_registration_error_counts_as_invalid() -> None:
    class Failing(ScriptedRegistrar):
        def register(
            self, source: object, target: object, initial: np.ndarray | None = None
        ) -> Registration:
            raise RegistrationError('no correspondences')

    tracker = FrameTracker(Failing([]), HOLD)
    tracker.process(frame(0), 0)
    result = tracker.process(frame(1), 1)
    assert result.status is TrackStatus.INVALID and result.registration is None
    assert result.reason == 'no correspondences' and tracker.num_invalid == 1


class Raising(ScriptedRegistrar):
    """Registers as scripted, but raises the exceptions in the script."""

    def register(
        self, source: object, target: object, initial: np.ndarray | None = None
    ) -> Registration:
        outcome = super().register(source, target, initial)
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome


@pytest.mark.parametrize(
    'error',
    [
        RuntimeError('CUDA error: device-side assert'),
        np.linalg.LinAlgError('SVD did not converge'),
        ZeroDivisionError('division by zero'),
        KeyError('missing'),
    ],
)
def test_unexpected_registrar_error_is_an_invalid_frame(error: Exception) -> None:
    step = make_transform((0, 0, 5), (0.5, 0, 0))
    tracker = FrameTracker(
        Raising([good(step), error, error, good(step)]),
        TrackerConfig(max_invalid_in_row=2, predict_on_invalid=False),
    )
    tracker.process(frame(0), 0)
    tracker.process(frame(1), 1)
    first = tracker.process(frame(2), 2)
    assert first.status is TrackStatus.INVALID and first.registration is None
    assert first.reason == f'registrar failed: {type(error).__name__}: {error}'
    np.testing.assert_array_equal(first.T_odom_current, step)
    np.testing.assert_array_equal(first.T_prev_current, np.eye(4))
    assert not first.reinitialised and tracker.num_invalid == 1
    # Counted like any invalid registration: max_invalid_in_row applies.
    second = tracker.process(frame(3), 3)
    assert second.status is TrackStatus.INVALID and second.reinitialised
    assert tracker.num_invalid == 2 and tracker.num_reinitialisations == 1
    after = tracker.process(frame(4), 4)
    assert after.status is TrackStatus.OK
    np.testing.assert_allclose(after.T_odom_current, step @ step)
    source, target = tracker.registrar.calls[-1]
    np.testing.assert_array_equal(source, frame(4))
    np.testing.assert_array_equal(target, frame(3))


def test_register_input_error_propagates_and_leaves_state() -> None:
    tracker = FrameTracker(Raising([InputError('cloud refused'), good()]))
    tracker.process(frame(0), 5)
    with pytest.raises(InputError, match='cloud refused'):
        tracker.process(frame(1), 7)
    assert tracker.num_frames == 1 and tracker.num_invalid == 0
    # The refused frame's stamp is forgotten: an earlier stamp is no loop.
    assert tracker.process(frame(2), 6).status is TrackStatus.OK


def test_prepare_error_propagates_and_leaves_state() -> None:
    tracker = FrameTracker(IcpRegistrar())
    with pytest.raises(InputError, match='need at least 3 points'):
        tracker.process(np.zeros((2, 3)), 0)
    assert not tracker.has_reference and tracker.num_frames == 0


@pytest.mark.parametrize('restart', [False, True])
def test_backwards_stamp_resets(restart: bool) -> None:
    step = make_transform((0, 0, 5), (0.5, 0, 0))
    registrar = ScriptedRegistrar([good(step), good(step)])
    tracker = FrameTracker(registrar, TrackerConfig(restart_pose_on_reset=restart))
    tracker.process(frame(0), 10 * SECOND_NS)
    tracker.process(frame(1), 11 * SECOND_NS)
    looped = tracker.process(frame(2), 2 * SECOND_NS)
    assert looped.status is TrackStatus.RESET
    assert looped.reason == 'stamp went backwards by 9.000 s'
    assert tracker.num_resets == 1 and len(registrar.calls) == 1
    expected = np.eye(4) if restart else step
    np.testing.assert_allclose(looped.T_odom_current, expected)
    after = tracker.process(frame(3), 3 * SECOND_NS)
    assert after.status is TrackStatus.OK
    np.testing.assert_array_equal(registrar.calls[1][1], frame(2))
    np.testing.assert_allclose(after.T_odom_current, expected @ step)


def test_equal_stamp_is_not_a_reset() -> None:
    tracker = FrameTracker(ScriptedRegistrar([good()]))
    tracker.process(frame(0), 7)
    assert tracker.process(frame(1), 7).status is TrackStatus.OK


def test_reset_request_makes_next_frame_reference() -> None:
    step = make_transform((0, 0, 5), (0.5, 0, 0))
    registrar = ScriptedRegistrar([good(step), good(step)])
    tracker = FrameTracker(registrar)
    tracker.process(frame(0), 0)
    tracker.process(frame(1), 1)
    tracker.reset()
    kept = tracker.process(frame(2), 2)
    assert kept.status is TrackStatus.RESET and kept.reason == 'reset requested'
    np.testing.assert_allclose(kept.T_odom_current, step)
    tracker.reset(restart_pose=True)
    restarted = tracker.process(frame(3), 3)
    np.testing.assert_array_equal(restarted.T_odom_current, np.eye(4))
    assert tracker.num_resets == 2 and len(registrar.calls) == 1


def test_config_validation() -> None:
    with pytest.raises(InputError, match='max_invalid_in_row must be >= 1'):
        TrackerConfig(max_invalid_in_row=0)


def test_constant_velocity_prior_is_the_last_motion_scaled_to_the_elapsed_time() -> None:
    step = make_transform((0.0, 0.0, 4.0), (0.3, 0.1, 0.0))
    registrar = ScriptedRegistrar([good(step), good(step), bad(), good(step), good(step)])
    tracker = FrameTracker(
        registrar, TrackerConfig(motion_prior='constant_velocity', predict_on_invalid=False)
    )
    tracker.process(frame(0), 0)
    tracker.process(frame(1), SECOND_NS)  # no motion known yet: no prior
    tracker.process(frame(2), 2 * SECOND_NS)  # 1 s after the reference: the last motion
    tracker.process(frame(3), 3 * SECOND_NS)  # invalid; frame 2 stays the reference
    tracker.process(frame(4), 4 * SECOND_NS)  # 2 s after frame 2: twice the motion
    assert registrar.initials[0] is None
    np.testing.assert_allclose(registrar.initials[1], step, atol=1e-12)
    np.testing.assert_allclose(registrar.initials[3], step @ step, atol=1e-9)
    # A reset forgets the motion: the first registration after it has no prior.
    tracker.reset()
    tracker.process(frame(5), 5 * SECOND_NS)
    tracker.process(frame(6), 6 * SECOND_NS)
    assert len(registrar.initials) == 5 and registrar.initials[4] is None


def test_motion_prior_none_never_offers_a_guess() -> None:
    step = make_transform((0.0, 0.0, 4.0), (0.3, 0.1, 0.0))
    registrar = ScriptedRegistrar([good(step)] * 3)
    tracker = FrameTracker(registrar)  # the default: no prior
    for i in range(4):
        tracker.process(frame(i), i * SECOND_NS)
    assert registrar.initials == [None, None, None]
    with pytest.raises(InputError, match='motion_prior'):
        TrackerConfig(motion_prior='kalman')


def test_scale_motion_is_the_constant_twist_extrapolation() -> None:
    T = make_transform((3.0, -8.0, 20.0), (1.2, -0.4, 0.3))
    np.testing.assert_allclose(scale_motion(T, 1.0), T, atol=1e-12)
    np.testing.assert_allclose(scale_motion(T, 0.0), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(scale_motion(T, 3.0), T @ T @ T, atol=1e-9)
    half = scale_motion(T, 0.5)
    np.testing.assert_allclose(half @ half, T, atol=1e-9)
    tiny = make_transform((1e-8, 0.0, 0.0), (0.5, 0.0, 0.0))
    np.testing.assert_allclose(scale_motion(tiny, 2.0), tiny @ tiny, atol=1e-12)


# Frames (REP-105) ------------------------------------------------------------------------------


def test_parse_extrinsic_rpy_and_quaternion_agree() -> None:
    from scipy.spatial.transform import Rotation

    from ropnet_ros.odometry import parse_extrinsic

    np.testing.assert_array_equal(parse_extrinsic(''), np.eye(4))
    rpy = parse_extrinsic('0.2 -0.1 1.5 0.1 -0.2 1.2')
    expected = Rotation.from_euler('xyz', [0.1, -0.2, 1.2]).as_matrix()  # Rz @ Ry @ Rx
    np.testing.assert_allclose(rpy[:3, :3], expected, atol=1e-12)
    np.testing.assert_allclose(rpy[:3, 3], [0.2, -0.1, 1.5])
    q = Rotation.from_matrix(expected).as_quat()
    quaternion = parse_extrinsic('0.2, -0.1, 1.5, ' + ', '.join(f'{v:.15f}' for v in q))
    np.testing.assert_allclose(quaternion, rpy, atol=1e-12)
    for text in ('1 2 3', 'a b c d e f', '0 0 0 0 0 0 0', '0 0 0 0 0 nan'):
        with pytest.raises(InputError, match='sensor_to_base'):
            parse_extrinsic(text)


def test_tracker_with_extrinsic_recovers_the_base_trajectory() -> None:
    from ropnet_ros.odometry import base_pose, parse_extrinsic

    scene = synthetic_scene()
    X = parse_extrinsic('0.6 0.1 1.2 0.05 0.3 -0.4')  # T_base_sensor: tilted, offset
    base_poses = [make_transform((0, 0, 0), (0.0, 0.0, 0.0))]
    for step in [
        make_transform((0.0, 0.0, 4.0), (0.25, 0.02, 0.0)),
        make_transform((0.0, 1.0, -3.0), (0.20, -0.05, 0.01)),
        make_transform((0.5, 0.0, 5.0), (0.30, 0.04, -0.02)),
    ]:
        base_poses.append(base_poses[-1] @ step)
    tracker = FrameTracker(IcpRegistrar(max_distance_m=1.0, iterations=60))
    for k, T_world_base in enumerate(base_poses):
        T_world_sensor = T_world_base @ X
        result = tracker.process(scene_in_sensor(scene, T_world_sensor), k * SECOND_NS // 10)
        T_odom_base = base_pose(result.T_odom_current, X)
        expected = np.linalg.inv(base_poses[0]) @ T_world_base
        np.testing.assert_allclose(T_odom_base[:3, 3], expected[:3, 3], atol=2e-3)
        assert rotation_error_deg(T_odom_base, expected) < 0.05
    # The sensor's own pose is not the base's (the lever arm of a turning base).
    assert np.linalg.norm(result.T_odom_current[:3, 3] - expected[:3, 3]) > 0.05
    np.testing.assert_array_equal(base_pose(result.T_odom_current, None), result.T_odom_current)


# Deskewing -------------------------------------------------------------------------------------


def _se3_exp(twist: np.ndarray) -> np.ndarray:
    """(4, 4) ``exp`` of a (6,) twist ``[v, w]`` (the inverse of ``se3_log``)."""
    from scipy.spatial.transform import Rotation

    from ropnet_core.deskew import _left_jacobians

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(twist[3:]).as_matrix()
    T[:3, 3] = _left_jacobians(twist[None, 3:])[0] @ twist[:3]
    return T


def _skewed_frames(twists: list[np.ndarray], dt_s: float, times: np.ndarray):
    """Clouds of a sensor whose body twist (6,) ``[v, w]`` is constant over each sweep and
    changes between sweeps; each point is seen from the pose of its own instant."""
    from ropnet_core.deskew import interpolate_motion
    from ropnet_ros.messages import se3_log

    scene = synthetic_scene(3000)
    scene = scene[np.random.default_rng(4).permutation(len(scene))]
    poses, clouds = [], []
    pose = np.eye(4)
    for twist in twists:
        motion = _se3_exp(twist * dt_s)
        np.testing.assert_allclose(se3_log(motion), twist * dt_s, atol=1e-9)
        poses.append(pose)
        R, t = interpolate_motion(motion, times / dt_s)
        cloud = np.empty_like(scene)
        for rows in np.array_split(np.arange(len(scene)), 30):
            during = np.eye(4)
            during[:3, :3], during[:3, 3] = R[rows[0]], t[rows[0]]
            cloud[rows] = scene_in_sensor(scene[rows], pose @ during)
        clouds.append(cloud)
        pose = pose @ motion
    return poses, clouds


def test_deskewing_tracker_beats_the_skewed_one() -> None:
    dt_s = 0.1
    # Accelerating from 4 to 9 m/s while the yaw rate grows: the skew differs frame to frame.
    twists = [
        np.array([4.0 + k, 0.3 * k, 0.0, 0.0, 0.02 * k, np.radians(20.0 + 12.0 * k)])
        for k in range(6)
    ]
    times = np.repeat(np.linspace(0.0, dt_s, 30, endpoint=False), 100)
    poses, clouds = _skewed_frames(twists, dt_s, times)
    errors = {}
    for deskew in (False, True):
        tracker = FrameTracker(
            IcpRegistrar(max_distance_m=1.5, iterations=80), TrackerConfig(deskew=deskew)
        )
        worst = 0.0
        for k, cloud in enumerate(clouds):
            result = tracker.process(cloud, k * SECOND_NS // 10, times)
            assert result.status is (TrackStatus.OK if k else TrackStatus.FIRST)
            assert result.deskewed == (deskew and k >= 2)
            error = np.linalg.norm(result.T_odom_current[:3, 3] - poses[k][:3, 3])
            worst = max(worst, float(error))
        errors[deskew] = worst
        print(f'deskew {deskew}: worst position error {worst:.4f} m')
        assert tracker.num_deskewed == (len(clouds) - 2 if deskew else 0)
    assert errors[True] < 0.6 * errors[False], errors


def test_deskew_needs_times_a_motion_and_sane_times() -> None:
    registrar = ScriptedRegistrar([good(make_transform((0, 0, 1), (0.1, 0, 0)))] * 3)
    tracker = FrameTracker(registrar, TrackerConfig(deskew=True))
    times = np.zeros(4)
    assert not tracker.process(frame(0), 0, times).deskewed  # first frame: no motion yet
    assert not tracker.process(frame(1), SECOND_NS // 10).deskewed  # no times
    result = tracker.process(frame(2), 2 * SECOND_NS // 10, np.array([0.0, 0.01, 0.02, 50.0]))
    assert not result.deskewed and 'wrong time unit' in result.deskew_error
    result = tracker.process(frame(3), 3 * SECOND_NS // 10, np.array([0.0, 0.01, 0.02, 0.03]))
    assert result.deskewed and result.points is not None
    assert not np.allclose(result.points, frame(3))
