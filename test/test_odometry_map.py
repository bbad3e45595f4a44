"""The tracker with ``target='local_map'``: scan-to-map ICP, the registrar where it is needed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_deskew_replay import LIDAR, PlaneIcpRegistrar

from ropnet_core.errors import InputError
from ropnet_ros.errors import ParameterError
from ropnet_ros.odometry import FrameTracker, MapTrackingConfig, TrackerConfig, TrackStatus
from ropnet_ros.params import NodeSettings, tracker_config
from ropnet_ros.scenes import make_scenario
from ropnet_ros.simulate import simulate_frames


class CountingRegistrar(PlaneIcpRegistrar):
    """The point-to-plane double, counting the frames it registers."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0
        self.prepared = 0

    def prepare(self, cloud: np.ndarray) -> tuple:
        self.prepared += 1
        return super().prepare(cloud)

    def register(self, source: tuple, target: tuple, initial: np.ndarray | None = None):
        self.calls += 1
        return super().register(source, target, initial)


@pytest.fixture(scope='module')
def street_frames() -> list:
    """30 sweeps of a rolling-shutter LiDAR down the simulated street at 10 Hz (5 m/s)."""
    scenario = make_scenario('street', 3, 3.0, rolling_shutter=True, speed_m_s=5.0)
    scenario = dataclasses.replace(scenario, sensor=LIDAR)
    return list(simulate_frames(scenario, 30, seed=3))


def map_tracker(registrar: CountingRegistrar, backend: str = 'auto') -> FrameTracker:
    config = TrackerConfig(
        motion_prior='constant_velocity',
        deskew=True,
        target='local_map',
        local_map=MapTrackingConfig(voxel_size_m=0.5, radius_m=40.0, backend=backend),
    )
    return FrameTracker(registrar, config)


def position_errors(results: list, frames: list) -> np.ndarray:
    """(K,) distance (m) of each tracked pose from the truth, both relative to the first."""
    T_world_first = frames[0].T_world_sensor
    errors = []
    for result, frame in zip(results, frames, strict=True):
        truth = np.linalg.inv(T_world_first) @ frame.T_world_sensor
        errors.append(np.linalg.norm(result.T_odom_current[:3, 3] - truth[:3, 3]))
    return np.array(errors)


def track(tracker: FrameTracker, frames: list) -> list:
    return [tracker.process(f.points, f.stamp_ns, f.times_s) for f in frames]


def test_local_map_recovers_the_street_and_calls_the_registrar_at_start_up(
    street_frames: list,
) -> None:
    registrar = CountingRegistrar()
    tracker = map_tracker(registrar)
    results = track(tracker, street_frames)
    assert [r.status for r in results[1:]] == [TrackStatus.OK] * 29
    # Start-up (no motion known): the registrar; while the map holds only the first sweep
    # (skewed: it came before any motion) the map ICP may fail its fitness check and the
    # registrar takes the frame again; from then on the map.
    registered_to = [r.registered_to for r in results]
    assert registered_to[:2] == ['', 'frame']
    assert registered_to[4:] == ['local_map'] * 26
    assert registrar.calls <= 3
    assert tracker.num_map_registrations == 29 - registrar.calls
    errors = position_errors(results, street_frames)
    print(f'position error: max {errors.max():.3f} m, final {errors[-1]:.3f} m')
    assert errors.max() < 0.15, errors
    assert tracker.local_map is not None and tracker.local_map.map.num_points > 0
    # The map's inlier status colours the frame: one score per input point, 0 or 1.
    overlap = results[-1].registration.overlap_score
    assert overlap.shape == (street_frames[-1].points.shape[0],)
    assert set(np.unique(overlap)) <= {0.0, 1.0} and overlap.mean() > 0.6
    assert results[-1].relative_covariance is not None


def test_frames_the_map_registers_are_not_prepared_for_the_registrar(
    street_frames: list,
) -> None:
    registrar = CountingRegistrar()
    tracker = map_tracker(registrar)
    results = track(tracker, street_frames[:12])
    assert tracker.num_map_registrations >= 8
    # The first frame (the registrar registers the next onto it), the frames the registrar
    # registered, and the reference each of them was registered onto, at most.
    assert registrar.prepared == tracker.num_prepared
    assert registrar.prepared <= 1 + 2 * registrar.calls
    assert registrar.prepared < len(results) - 6
    # After map registrations the registrar still gets a prepared reference: a jerk.
    frame = street_frames[12]
    jerked = frame.points + np.array([0.0, 6.0, 0.0], dtype=np.float32)
    result = tracker.process(jerked, frame.stamp_ns, frame.times_s)
    assert result.registered_to == 'frame'
    assert registrar.prepared == tracker.num_prepared


def test_a_reference_the_registrar_refuses_makes_its_registration_invalid(
    street_frames: list,
) -> None:
    class RefusingReference(CountingRegistrar):
        allowed: int | None = None
        """Clouds still prepared before it refuses; None: all."""

        def prepare(self, cloud: np.ndarray) -> tuple:
            if self.allowed is not None:
                if self.allowed == 0:
                    raise InputError('cloud refused')
                self.allowed -= 1
            return super().prepare(cloud)

    registrar = RefusingReference()
    tracker = map_tracker(registrar)
    results = track(tracker, street_frames[:8])
    assert results[-1].registered_to == 'local_map'
    # The map took the last frame unprepared. A jerk sends the next to the registrar, which
    # prepares the current frame but refuses the reference: an invalid registration.
    registrar.allowed = 1
    frame = street_frames[8]
    jerked = frame.points + np.array([0.0, 6.0, 0.0], dtype=np.float32)
    result = tracker.process(jerked, frame.stamp_ns, frame.times_s)
    assert result.status is TrackStatus.PREDICTED
    assert result.reason.startswith('the reference cannot be prepared: cloud refused')


def test_previous_target_registers_every_frame_with_the_registrar(street_frames: list) -> None:
    registrar = CountingRegistrar()
    tracker = FrameTracker(registrar, TrackerConfig(motion_prior='constant_velocity'))
    results = track(tracker, street_frames[:6])
    assert registrar.calls == 5
    assert {r.registered_to for r in results[1:]} == {'frame'}
    assert tracker.local_map is None


def test_after_a_reset_or_a_drop_out_the_registrar_registers_again(street_frames: list) -> None:
    registrar = CountingRegistrar()
    tracker = map_tracker(registrar)
    track(tracker, street_frames[:8])
    start_up = registrar.calls
    tracker.reset()
    after_reset = track(tracker, street_frames[8:15])
    assert after_reset[0].status is TrackStatus.RESET
    assert after_reset[1].registered_to == 'frame'
    assert [r.registered_to for r in after_reset[-3:]] == ['local_map'] * 3
    calls = registrar.calls
    assert start_up + 1 <= calls <= start_up + 2
    # Six sweeps lost: the gap is a drop-out, so the registrar goes first.
    after_gap = track(tracker, street_frames[21:24])
    assert [r.registered_to for r in after_gap] == ['frame', 'local_map', 'local_map']
    assert registrar.calls == calls + 1
    assert {r.status for r in after_gap} == {TrackStatus.OK}


def test_a_jerk_that_the_map_cannot_explain_goes_to_the_registrar(street_frames: list) -> None:
    registrar = CountingRegistrar()
    tracker = map_tracker(registrar)
    track(tracker, street_frames[:6])
    calls = registrar.calls
    # The sensor jerked 6 m sideways: out of the map ICP's reach from the prediction.
    frame = street_frames[6]
    jerked = frame.points + np.array([0.0, 6.0, 0.0], dtype=np.float32)
    result = tracker.process(jerked, frame.stamp_ns, frame.times_s)
    assert registrar.calls == calls + 1
    assert result.registered_to == 'frame'


def test_tracking_parameters_build_the_map_config() -> None:
    settings = NodeSettings.from_values(
        {
            'tracking.target': 'local_map',
            'local_map.voxel_size_m': 0.4,
            'local_map.max_points_per_voxel': 8,
            'registration.min_range_m': 1.5,
        }
    )
    config = tracker_config(settings)
    assert config.target == 'local_map'
    assert config.local_map.voxel_size_m == 0.4
    assert config.local_map.max_points_per_voxel == 8
    assert config.local_map.min_range_m == 1.5
    assert tracker_config(NodeSettings.from_values({})).target == 'previous'
    with pytest.raises(ParameterError, match='tracking.target'):
        NodeSettings.from_values({'tracking.target': 'map'})
    with pytest.raises(ParameterError, match='local_map.radius_m'):
        NodeSettings.from_values({'local_map.radius_m': 2.0, 'registration.min_range_m': 3.0})
