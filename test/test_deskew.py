"""Tests of ropnet_core.deskew: time fields, SE(3) interpolation, exact motion compensation."""

from __future__ import annotations

import numpy as np
import pytest
from icp_double import make_transform, synthetic_scene

from ropnet_core.deskew import (
    TimeField,
    deskew_points,
    guess_time_field,
    interpolate_motion,
    point_times_s,
)
from ropnet_core.errors import InputError
from ropnet_ros.odometry import scale_motion


@pytest.mark.parametrize(
    ('names', 'expected'),
    [
        (('x', 'y', 'z', 'intensity', 't', 'ring'), TimeField('t', 'ns', 'relative')),
        (('x', 'y', 'z', 'ring', 'time'), TimeField('time', 's', 'relative')),
        (('x', 'y', 'z', 'timestamp'), TimeField('timestamp', 's', 'absolute')),
        (('x', 'y', 'z', 'offset_time'), TimeField('offset_time', 'ns', 'relative')),
        (('x', 'y', 'z', 'intensity'), None),
    ],
)
def test_known_time_fields_are_guessed(names, expected) -> None:
    assert guess_time_field(names) == expected


def test_time_field_overrides() -> None:
    names = ('x', 'y', 'z', 't', 'stamp_us')
    assert guess_time_field(names, 'stamp_us', 'us') == TimeField('stamp_us', 'us', 'relative')
    assert guess_time_field(names, 't', 'ms') == TimeField('t', 'ms', 'relative')
    assert guess_time_field(names, 'missing') is None
    assert guess_time_field(names, base='absolute') == TimeField('t', 'ns', 'absolute')
    with pytest.raises(InputError, match='time unit'):
        guess_time_field(names, unit='hours')


def test_point_times_relative_and_absolute() -> None:
    stamp_ns = 1_700_000_000_123_456_789
    relative = point_times_s(
        np.array([0, 50_000_000], np.uint32), TimeField('t', 'ns', 'relative'), stamp_ns
    )
    np.testing.assert_allclose(relative, [0.0, 0.05])
    absolute_s = np.array([stamp_ns * 1e-9, stamp_ns * 1e-9 + 0.075])
    times = point_times_s(absolute_s, TimeField('timestamp', 's', 'absolute'), stamp_ns)
    np.testing.assert_allclose(times, [0.0, 0.075], atol=1e-6)


def test_interpolate_motion_is_the_constant_twist() -> None:
    T = make_transform((3.0, -2.0, 20.0), (0.8, 0.3, -0.1))
    R, t = interpolate_motion(T, np.array([0.0, 1.0, 0.5, -1.0, 2.0]))
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(R[1], T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(t[1], T[:3, 3], atol=1e-12)
    half = np.eye(4)
    half[:3, :3], half[:3, 3] = R[2], t[2]
    np.testing.assert_allclose(half @ half, T, atol=1e-12)
    for k, factor in ((3, -1.0), (4, 2.0)):
        expected = scale_motion(T, factor) if factor > 0 else np.linalg.inv(T)
        np.testing.assert_allclose(R[k], expected[:3, :3], atol=1e-10)
        np.testing.assert_allclose(t[k], expected[:3, 3], atol=1e-10)


def _sweep(scene, T_world_start, T_prev_current, dt_s, times_s):
    """Each point seen from the sensor at its own instant (constant twist from the start)."""
    R, t = interpolate_motion(T_prev_current, times_s / dt_s)
    out = np.empty_like(scene)
    for i, (Ri, ti) in enumerate(zip(R, t, strict=True)):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = Ri, ti
        T_sensor_world = np.linalg.inv(T_world_start @ pose)
        out[i] = T_sensor_world[:3, :3] @ scene[i] + T_sensor_world[:3, 3]
    return out


def test_beams_fired_together_are_deskewed_exactly() -> None:
    # A spinning LiDAR's beams share each column's time: 16 beams x 40 columns here.
    scene = synthetic_scene(640)
    T_world_start = make_transform((0.0, 0.0, 10.0), (1.0, 0.5, 0.0))
    motion = make_transform((0.5, 0.2, 8.0), (1.2, 0.1, 0.02))
    times = np.repeat(np.linspace(0.0, 0.0975, 40), 16)
    measured = _sweep(scene, T_world_start, motion, 0.1, times)
    at_stamp = np.linalg.inv(T_world_start)
    expected = scene @ at_stamp[:3, :3].T + at_stamp[:3, 3]
    np.testing.assert_allclose(deskew_points(measured, times, motion, 0.1), expected, atol=1e-9)


def test_deskew_recovers_the_cloud_at_the_stamp() -> None:
    scene = synthetic_scene(600)
    T_world_start = make_transform((0.0, 0.0, 10.0), (1.0, 0.5, 0.0))
    motion = make_transform((0.5, 0.2, 8.0), (1.2, 0.1, 0.02))  # over 0.1 s: 12 m/s, 80 deg/s
    times = np.linspace(0.0, 0.0999, len(scene))
    measured = _sweep(scene, T_world_start, motion, 0.1, times)
    at_stamp = np.linalg.inv(T_world_start)
    expected = scene @ at_stamp[:3, :3].T + at_stamp[:3, 3]
    assert np.abs(measured - expected).max() > 0.5  # the skew is large
    corrected = deskew_points(measured, times, motion, 0.1)
    np.testing.assert_allclose(corrected, expected, atol=1e-9)
    # normals turn with their points
    normals = np.tile([0.0, 0.0, 1.0], (len(scene), 1))
    with_normals = deskew_points(np.c_[measured, normals], times, motion, 0.1)
    np.testing.assert_allclose(with_normals[:, :3], expected, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(with_normals[:, 3:], axis=1), 1.0, atol=1e-12)
    # float32 in, float32 out
    assert deskew_points(measured.astype(np.float32), times, motion, 0.1).dtype == np.float32


def test_deskew_refuses_bad_input() -> None:
    points = np.zeros((4, 3))
    motion = make_transform((0, 0, 1), (0.1, 0, 0))
    with pytest.raises(InputError, match='wrong time unit'):
        deskew_points(points, np.array([0.0, 0.01, 0.02, 30.0]), motion, 0.1)
    with pytest.raises(InputError, match='must match'):
        deskew_points(points, np.zeros(3), motion, 0.1)
    with pytest.raises(InputError, match='dt_s'):
        deskew_points(points, np.zeros(4), motion, 0.0)
    with pytest.raises(InputError, match='finite'):
        deskew_points(points, np.array([0.0, np.nan, 0.0, 0.0]), motion, 0.1)


def test_se3_exp_log_and_mean_motion() -> None:
    from ropnet_core.deskew import mean_motion, se3_exp, se3_log
    from ropnet_ros.messages import se3_log as messages_se3_log

    T = make_transform((3.0, -2.0, 20.0), (0.8, 0.3, -0.1))
    np.testing.assert_allclose(se3_log(T), messages_se3_log(T), atol=1e-12)
    np.testing.assert_allclose(se3_exp(se3_log(T)), T, atol=1e-12)
    # Same velocity over different durations: the mean is that velocity.
    np.testing.assert_allclose(
        mean_motion([(T, 0.1), (scale_motion(T, 2.0), 0.2)], 0.1), T, atol=1e-10
    )
    slow, fast = scale_motion(T, 0.5), scale_motion(T, 1.5)
    np.testing.assert_allclose(mean_motion([(slow, 0.1), (fast, 0.1)], 0.1), T, atol=1e-10)
    with pytest.raises(InputError, match='at least one'):
        mean_motion([], 0.1)


def test_rotation_vector_matches_scipy_near_zero_and_pi() -> None:
    from scipy.spatial.transform import Rotation

    from ropnet_core.deskew import rotation_vector

    rotvecs = Rotation.random(400, random_state=3).as_rotvec()
    axes = rotvecs / np.linalg.norm(rotvecs, axis=1, keepdims=True)
    rotvecs[:100] = axes[:100] * 1e-9  # near the identity
    rotvecs[100:200] = axes[100:200] * 1e-3
    rotvecs[200:300] = axes[200:300] * (np.pi - 1e-6)  # near a half turn
    for rotvec in rotvecs:
        expected = Rotation.from_rotvec(rotvec).as_matrix()
        recovered = rotation_vector(expected)
        if np.linalg.norm(rotvec) > np.pi - 1e-3 and recovered @ rotvec < 0:
            recovered = -recovered  # a half turn about -axis is the same rotation
        np.testing.assert_allclose(recovered, rotvec, atol=1e-9)
