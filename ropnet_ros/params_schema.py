"""The schema of ``register_node``'s parameters (ROS-free): names, defaults, ranges, descriptions.

Grouped parameters are dotted like KISS-ICP's (``registration.voxel_size_m``); in a parameter
YAML file they nest (``registration: {voxel_size_m: ...}``). :data:`PARAMETERS` lists every
parameter with its default, description, range and whether it is read-only (fixed once the node
has started); :mod:`ropnet_ros.params` validates a set of values against it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ropnet_ros.errors import ParameterError

__all__ = [
    'PARAMETERS',
    'SPECS',
    'ParameterSpec',
    'ParameterValue',
    'default_values',
    'nested_defaults',
]

ParameterValue = bool | int | float | str


@dataclass(frozen=True)
class ParameterSpec:
    """One node parameter.

    Attributes:
        name: dotted name.
        default: default value; its type is the parameter's type.
        description: one line for the descriptor and ``--help``.
        read_only: fixed after start-up.
        min_value: lowest allowed number (inclusive), or None.
        max_value: highest allowed number (inclusive), or None.
        choices: allowed strings, or None.
    """

    name: str
    default: ParameterValue
    description: str
    read_only: bool = False
    min_value: float | None = None
    max_value: float | None = None
    choices: tuple[str, ...] | None = None

    def validate(self, value: Any) -> ParameterValue:
        """``value`` converted to the parameter's type (int -> float allowed), or raise."""
        kind = type(self.default)
        if kind is bool:
            if not isinstance(value, bool):
                raise ParameterError(f'{self.name} must be a bool, got {value!r}')
        elif kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ParameterError(f'{self.name} must be an integer, got {value!r}')
        elif kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(f'{self.name} must be a number, got {value!r}')
            value = float(value)
            if not math.isfinite(value):
                raise ParameterError(f'{self.name} must be finite, got {value}')
        elif not isinstance(value, str):
            raise ParameterError(f'{self.name} must be a string, got {value!r}')
        if self.min_value is not None and value < self.min_value:
            raise ParameterError(f'{self.name} must be >= {self.min_value}, got {value}')
        if self.max_value is not None and value > self.max_value:
            raise ParameterError(f'{self.name} must be <= {self.max_value}, got {value}')
        if self.choices is not None and value not in self.choices:
            raise ParameterError(f'{self.name} must be one of {list(self.choices)}, got {value!r}')
        return value


PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec(
        'checkpoint', '', 'ROPNet checkpoint file; empty: the packaged default', read_only=True
    ),
    ParameterSpec(
        'checkpoint_retry_s',
        5.0,
        'when the checkpoint fails to load at start: seconds between further attempts, the '
        'node running and refusing clouds meanwhile; 0: the node stops at start',
        read_only=True,
        min_value=0.0,
        max_value=3600.0,
    ),
    ParameterSpec(
        'device', 'cpu', "torch device of the network: 'cpu', 'cuda' or 'cuda:N'", read_only=True
    ),
    ParameterSpec('odom_frame', 'odom', 'frame_id of the odometry and the TF parent'),
    ParameterSpec(
        'base_frame', '', "child_frame_id of the odometry and TF; empty: the cloud's frame_id"
    ),
    ParameterSpec('publish_tf', True, 'broadcast TF odom_frame -> child (needs tf2_ros)'),
    ParameterSpec(
        'frames.sensor_to_base',
        '',
        "T_base_sensor when tf2 cannot give base_frame <- the cloud's frame: "
        "'x y z roll pitch yaw' (m, rad) or 'x y z qx qy qz qw'; empty: identity",
    ),
    ParameterSpec(
        'frames.invert_tf',
        False,
        'broadcast base_frame -> odom_frame (the inverse) instead, for an odom frame that '
        'already has a parent',
    ),
    ParameterSpec(
        'publish_overlap_cloud',
        True,
        'publish ~/overlap_cloud (the frame coloured by its overlap score)',
    ),
    ParameterSpec(
        'qos.reliability',
        'best_effort',
        'reliability of the points subscription (sensor-data profile by default)',
        read_only=True,
        choices=('best_effort', 'reliable'),
    ),
    ParameterSpec(
        'qos.depth',
        5,
        'history depth of the points subscription',
        read_only=True,
        min_value=1,
        max_value=1000,
    ),
    ParameterSpec(
        'registration.voxel_size_m',
        0.0,
        'voxel edge of the downsampled cloud (m); 0: automatic, from the extent',
        read_only=True,
        min_value=0.0,
        max_value=100.0,
    ),
    ParameterSpec(
        'registration.max_dense_points',
        6000,
        'the voxel grows until the downsampled cloud has at most this many points',
        read_only=True,
        min_value=8,
        max_value=10_000_000,
    ),
    ParameterSpec(
        'registration.min_range_m',
        0.0,
        'points closer to the sensor are dropped (m)',
        read_only=True,
        min_value=0.0,
        max_value=1000.0,
    ),
    ParameterSpec(
        'registration.max_range_m',
        0.0,
        'points farther from the sensor are dropped (m); 0: no limit',
        read_only=True,
        min_value=0.0,
        max_value=10000.0,
    ),
    ParameterSpec(
        'registration.num_points',
        717,
        'points per cloud fed to the network',
        read_only=True,
        min_value=8,
        max_value=65536,
    ),
    ParameterSpec(
        'registration.refine',
        True,
        'refine the network transform with point-to-plane ICP',
        read_only=True,
    ),
    ParameterSpec(
        'registration.refine_objective',
        'symmetric',
        "ICP objective: 'symmetric' (residuals along the mean of both normals, less "
        "bias on curved surfaces) or 'plane' (target normals only)",
        read_only=True,
        choices=('symmetric', 'plane'),
    ),
    ParameterSpec(
        'registration.refine_starts',
        8,
        'extra ICP starts, each turned 25 deg from the network estimate; the one '
        'that fits clearly more of the frame wins (widens the basin for large '
        'motions); 0: ICP from the network estimate only',
        read_only=True,
        min_value=0,
        max_value=64,
    ),
    ParameterSpec(
        'registration.refine_turn_candidates',
        2,
        'far ICP starts refined when the frame fits poorly: the estimate turned '
        '30 or 60 deg about a principal axis of the target (near-symmetric shapes); '
        'one wins only when it fits much more of the pair; 0: none',
        read_only=True,
        min_value=0,
        max_value=12,
    ),
    ParameterSpec(
        'registration.network_turns',
        6,
        'when the frame still fits poorly after the extra starts and the feature '
        'candidate, the network runs again on this many copies of the source turned '
        '30 deg about its centre (one batch); the refined estimate of a copy wins '
        'when it fits more of the pair; 0: none',
        read_only=True,
        min_value=0,
        max_value=64,
    ),
    ParameterSpec(
        'registration.refine_fitness_tolerance',
        0.01,
        "ICP's result replaces its start when it explains no less of the frame, or "
        'nearly as much (less this share) at a lower inlier RMSE; 0: no less only',
        read_only=True,
        min_value=0.0,
        max_value=1.0,
    ),
    ParameterSpec(
        'registration.refine_features',
        True,
        'when the frame still fits poorly, candidates from matched FPFH surface '
        'descriptors (Fast Global Registration), independent of the network; one '
        'wins when it fits clearly more of the pair within 75 deg of the network '
        'estimate',
        read_only=True,
    ),
    ParameterSpec(
        'registration.compile',
        False,
        'compile the network with torch.compile (faster registrations; the node '
        'compiles it at start, seconds to a minute, and needs a C++ compiler on a '
        'CPU)',
        read_only=True,
    ),
    ParameterSpec(
        'registration.min_fitness',
        0.3,
        'registrations with a lower inlier fraction are invalid',
        read_only=True,
        min_value=0.0,
        max_value=1.0,
    ),
    ParameterSpec(
        'registration.min_condition_ratio',
        0.02,
        'registrations whose point-to-plane information matrix is worse conditioned '
        '(smallest / largest eigenvalue) are invalid: planes, corridors; 0: off',
        read_only=True,
        min_value=0.0,
        max_value=1.0,
    ),
    ParameterSpec(
        'registration.min_quality',
        0.0,
        'registrations whose calibrated quality (the probability of being within 2 deg and '
        "2 % of the extent or 5 cm) is lower are invalid; 0: off. The packaged model's "
        'threshold (docs/quality.md) gives 99 % precision on tuning pairs but also rejects '
        'about half of the correct sequence frames',
        read_only=True,
        min_value=0.0,
        max_value=1.0,
    ),
    ParameterSpec(
        'tracking.max_invalid_in_row',
        5,
        'invalid registrations in a row before the current frame becomes the reference',
        min_value=1,
        max_value=100000,
    ),
    ParameterSpec(
        'tracking.reset_restarts_pose',
        False,
        'a reset (service or backwards stamp) restarts the pose at identity instead of continuing',
    ),
    ParameterSpec(
        'tracking.motion_prior',
        'none',
        "'constant_velocity': the last motion, scaled to the elapsed time, is a "
        'second start for the refinement (kept when it fits better than the '
        "network's estimate); 'none': the network's estimate only",
        choices=('constant_velocity', 'none'),
    ),
    ParameterSpec(
        'tracking.predict_on_invalid',
        True,
        'an invalid registration publishes the pose predicted at constant velocity (inflated '
        'covariance) and the next frame registers from it; false: the pose is held',
    ),
    ParameterSpec(
        'tracking.prediction_decay',
        0.5,
        'factor on the predicted velocity per further invalid frame in a row (towards rest)',
        min_value=0.0,
        max_value=1.0,
    ),
    ParameterSpec(
        'tracking.remap_degenerate',
        False,
        'a frame rejected only for degenerate geometry (corridor, plane) keeps the directions '
        'it constrains and takes the rest from the prediction',
    ),
    ParameterSpec(
        'tracking.target',
        'previous',
        "what each frame is registered onto: 'previous' (the last good frame, by the network "
        "and its refinement); 'local_map' (a voxel map of recent frames, by point-to-plane ICP "
        'from the motion prediction; the network at start-up, after a reset or drop-out and '
        'where the map ICP fits worse than local_map.min_fitness)',
        read_only=True,
        choices=('previous', 'local_map'),
    ),
    ParameterSpec(
        'local_map.voxel_size_m',
        1.0,
        'voxel edge of the local map (m); frames enter it voxelised at half of it and are '
        'registered voxelised at 1.5 times it',
        read_only=True,
        min_value=1e-4,
        max_value=100.0,
    ),
    ParameterSpec(
        'local_map.max_points_per_voxel',
        20,
        'most points a map voxel keeps; memory bound: map points <= this x occupied voxels '
        '<= this x (2 radius_m / voxel_size_m + 1)^3, 56 bytes each plus the k-d tree',
        read_only=True,
        min_value=1,
        max_value=1000,
    ),
    ParameterSpec(
        'local_map.radius_m',
        100.0,
        'map points farther than this from the sensor are dropped, frame points beyond it '
        'are not used (m)',
        read_only=True,
        min_value=1e-3,
        max_value=1e5,
    ),
    ParameterSpec(
        'local_map.max_correspondence_m',
        2.0,
        'first correspondence gate of the map ICP (m; then half a voxel); bounds the '
        'prediction error it recovers from',
        read_only=True,
        min_value=1e-4,
        max_value=1e3,
    ),
    ParameterSpec(
        'local_map.min_fitness',
        0.5,
        'a map registration explaining less of the frame (inliers within half a voxel) is '
        'a jerk: the network registers the frame instead',
        read_only=True,
        min_value=0.0,
        max_value=1.0,
    ),
    ParameterSpec(
        'local_map.backend',
        'auto',
        "'small_gicp' (a Gaussian voxel map and VGICP onto it, the pip extra 'lidar'), "
        "'numpy' (points with normals per voxel, point-to-plane ICP) or 'auto' (small_gicp "
        'where it is installed)',
        read_only=True,
        choices=('auto', 'numpy', 'small_gicp'),
    ),
    ParameterSpec(
        'local_map.num_threads',
        1,
        "small_gicp's OpenMP threads (beside torch's; its idle threads sleep, "
        'OMP_WAIT_POLICY=PASSIVE)',
        read_only=True,
        min_value=1,
        max_value=64,
    ),
    ParameterSpec(
        'deskew.enabled',
        True,
        'correct clouds with a per-point time field to their stamp at the mean velocity of '
        'the last two motions; clouds without one are registered as measured',
    ),
    ParameterSpec(
        'deskew.time_field',
        '',
        "per-point time field; empty: the first of 't' (ns), 'time' (s), 'timestamp' "
        "(s, absolute), 'offset_time' (ns)",
    ),
    ParameterSpec(
        'deskew.time_unit',
        'auto',
        "unit of the time field; 'auto': the known field's (else s)",
        choices=('auto', 's', 'ms', 'us', 'ns'),
    ),
    ParameterSpec(
        'deskew.time_base',
        'auto',
        "'relative': time since the cloud's stamp, 'absolute': since the epoch; 'auto': the "
        "known field's (else relative)",
        choices=('auto', 'relative', 'absolute'),
    ),
    ParameterSpec(
        'path.max_length',
        1000,
        'poses kept in ~/path (the newest); 0: ~/path is not published',
        min_value=0,
        max_value=1_000_000,
    ),
    ParameterSpec(
        'covariance.position_m2',
        1e-4,
        'pose variance of x, y, z (m^2)',
        min_value=1e-12,
        max_value=1e6,
    ),
    ParameterSpec(
        'covariance.rotation_rad2',
        1e-4,
        'pose variance of roll, pitch, yaw (rad^2)',
        min_value=1e-12,
        max_value=1e6,
    ),
    ParameterSpec(
        'covariance.linear_velocity_m2_s2',
        1e-2,
        'twist variance of vx, vy, vz',
        min_value=1e-12,
        max_value=1e6,
    ),
    ParameterSpec(
        'covariance.angular_velocity_rad2_s2',
        1e-2,
        'twist variance of wx, wy, wz',
        min_value=1e-12,
        max_value=1e6,
    ),
    ParameterSpec(
        'covariance.scale_by_quality', True, 'divide the covariances by the registration fitness'
    ),
    ParameterSpec(
        'diagnostics.period_s',
        1.0,
        'period of /diagnostics (s)',
        read_only=True,
        min_value=0.05,
        max_value=3600.0,
    ),
)

SPECS: dict[str, ParameterSpec] = {spec.name: spec for spec in PARAMETERS}


def default_values() -> dict[str, ParameterValue]:
    """Parameter name -> default."""
    return {spec.name: spec.default for spec in PARAMETERS}


def nested_defaults() -> dict[str, Any]:
    """The defaults as the nested mapping a ROS parameter YAML holds."""
    nested: dict[str, Any] = {}
    for spec in PARAMETERS:
        *groups, leaf = spec.name.split('.')
        node = nested
        for group in groups:
            node = node.setdefault(group, {})
        node[leaf] = spec.default
    return nested
