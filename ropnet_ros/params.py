"""The parameters of ``register_node``: one ROS-free schema for the node, its YAML and ``--help``.

Grouped parameters are dotted like KISS-ICP's (``registration.voxel_size_m``); in a parameter
YAML file they nest (``registration: {voxel_size_m: ...}``). :data:`PARAMETERS` (defined in
:mod:`ropnet_ros.params_schema`, re-exported here) lists every parameter with its default,
description, range and whether it is read-only (fixed once the node has started).
:meth:`NodeSettings.from_values` validates a complete set of values and raises
:class:`ropnet_ros.errors.ParameterError` with the reason; the registrar and the tracker are
configured from the settings here.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ropnet_core.errors import RegistrationError
from ropnet_ros.errors import ParameterError
from ropnet_ros.params_schema import (
    PARAMETERS,
    SPECS,
    ParameterSpec,
    ParameterValue,
    default_values,
    nested_defaults,
)

if TYPE_CHECKING:
    from ropnet_core.registration import Registrar
    from ropnet_ros.odometry import TrackerConfig

__all__ = [
    'PARAMETERS',
    'REGISTRAR_PARAMETERS',
    'SPECS',
    'NodeSettings',
    'ParameterSpec',
    'ParameterValue',
    'UnavailableRegistrar',
    'build_registrar',
    'default_values',
    'nested_defaults',
    'registrar_config_kwargs',
    'tracker_config',
]


REGISTRAR_PARAMETERS: dict[str, str] = {
    'checkpoint': 'network.checkpoint',
    'device': 'network.device',
    'registration.voxel_size_m': 'preparation.voxel_size_m',
    'registration.max_dense_points': 'preparation.max_dense_points',
    'registration.min_range_m': 'preparation.min_range_m',
    'registration.max_range_m': 'preparation.max_range_m',
    'registration.num_points': 'preparation.num_points',
    'registration.refine': 'refine.enabled',
    'registration.refine_objective': 'refine.objective',
    'registration.refine_starts': 'starts.count',
    'registration.refine_turn_candidates': 'starts.turn_candidates',
    'registration.network_turns': 'network_turns.count',
    'registration.refine_fitness_tolerance': 'refine.fitness_tolerance',
    'registration.refine_features': 'features.enabled',
    'registration.compile': 'network.compile',
    'registration.min_fitness': 'validation.min_fitness',
    'registration.min_condition_ratio': 'validation.min_condition_ratio',
    'registration.min_quality': 'validation.min_quality',
}
"""Node parameter -> dotted ``ropnet_core.registration.RegistrarConfig`` field (section.name)."""

_DEVICE = re.compile(r'^(cpu|cuda(:\d+)?)$')


def _check_combinations(v: Mapping[str, Any]) -> None:
    """Raise :class:`ParameterError` where values valid one by one do not go together (or a
    string parameter does not parse): device, frames, extrinsic, range limits, map radius."""
    if not _DEVICE.match(v['device']):
        raise ParameterError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {v['device']!r}")
    if not v['odom_frame']:
        raise ParameterError('odom_frame must not be empty')
    if v['base_frame'] == v['odom_frame']:
        raise ParameterError(f'base_frame must differ from odom_frame {v["odom_frame"]!r}')
    if v['frames.sensor_to_base'].strip():
        from ropnet_ros.odometry import parse_extrinsic

        try:
            parse_extrinsic(v['frames.sensor_to_base'])
        except ValueError as err:
            raise ParameterError(f'frames.sensor_to_base: {err}') from err
    if 0.0 < v['registration.max_range_m'] <= v['registration.min_range_m']:
        raise ParameterError(
            f'registration.max_range_m ({v["registration.max_range_m"]}) must exceed '
            f'registration.min_range_m ({v["registration.min_range_m"]})'
        )
    if v['registration.min_range_m'] >= v['local_map.radius_m']:
        raise ParameterError(
            f'local_map.radius_m ({v["local_map.radius_m"]}) must exceed '
            f'registration.min_range_m ({v["registration.min_range_m"]})'
        )


@dataclass(frozen=True)
class NodeSettings:
    """A validated, complete set of ``register_node`` parameters (see :data:`PARAMETERS`)."""

    checkpoint: str
    device: str
    odom_frame: str
    base_frame: str
    publish_tf: bool
    publish_overlap_cloud: bool
    qos_reliability: str
    qos_depth: int
    voxel_size_m: float
    max_dense_points: int
    min_range_m: float
    max_range_m: float
    num_points: int
    refine: bool
    refine_objective: str
    refine_starts: int
    refine_turn_candidates: int
    network_turns: int
    refine_fitness_tolerance: float
    refine_features: bool
    min_fitness: float
    min_condition_ratio: float
    max_invalid_in_row: int
    reset_restarts_pose: bool
    motion_prior: str
    pose_variances: tuple[float, ...]
    """(6,) x, y, z (m^2), roll, pitch, yaw (rad^2)."""
    twist_variances: tuple[float, ...]
    """(6,) vx, vy, vz (m^2/s^2), wx, wy, wz (rad^2/s^2)."""
    scale_covariance_by_quality: bool
    diagnostics_period_s: float
    values: dict[str, ParameterValue] = dataclasses.field(default_factory=dict)
    """The validated values by dotted name."""

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> NodeSettings:
        """Validate ``values`` (missing names take their defaults).

        Raises:
            ParameterError: an unknown name, a wrong type, a value out of range, or an
                inconsistent combination; the message says which and why.
        """
        unknown = sorted(set(values) - set(SPECS))
        if unknown:
            raise ParameterError(f'unknown parameters {unknown}')
        merged = default_values()
        merged.update({name: SPECS[name].validate(value) for name, value in values.items()})
        _check_combinations(merged)
        v = merged
        position, rotation = v['covariance.position_m2'], v['covariance.rotation_rad2']
        linear = v['covariance.linear_velocity_m2_s2']
        angular = v['covariance.angular_velocity_rad2_s2']
        return cls(
            checkpoint=v['checkpoint'],
            device=v['device'],
            odom_frame=v['odom_frame'],
            base_frame=v['base_frame'],
            publish_tf=v['publish_tf'],
            publish_overlap_cloud=v['publish_overlap_cloud'],
            qos_reliability=v['qos.reliability'],
            qos_depth=v['qos.depth'],
            voxel_size_m=v['registration.voxel_size_m'],
            max_dense_points=v['registration.max_dense_points'],
            min_range_m=v['registration.min_range_m'],
            max_range_m=v['registration.max_range_m'],
            num_points=v['registration.num_points'],
            refine=v['registration.refine'],
            refine_objective=v['registration.refine_objective'],
            refine_starts=v['registration.refine_starts'],
            refine_turn_candidates=v['registration.refine_turn_candidates'],
            network_turns=v['registration.network_turns'],
            refine_fitness_tolerance=v['registration.refine_fitness_tolerance'],
            refine_features=v['registration.refine_features'],
            min_fitness=v['registration.min_fitness'],
            min_condition_ratio=v['registration.min_condition_ratio'],
            max_invalid_in_row=v['tracking.max_invalid_in_row'],
            reset_restarts_pose=v['tracking.reset_restarts_pose'],
            motion_prior=v['tracking.motion_prior'],
            pose_variances=(position,) * 3 + (rotation,) * 3,
            twist_variances=(linear,) * 3 + (angular,) * 3,
            scale_covariance_by_quality=v['covariance.scale_by_quality'],
            diagnostics_period_s=v['diagnostics.period_s'],
            values=dict(v),
        )


def registrar_config_kwargs(
    settings: NodeSettings, config_fields: Iterable[str]
) -> dict[str, Any]:
    """Dotted ``RegistrarConfig`` fields and their values from the node's settings.

    Args:
        settings: validated parameters.
        config_fields: the dotted field names ``RegistrarConfig`` has
            (``ropnet_core.registration.config.field_paths()``); parameters it lacks are left
            out, so the config keeps its own default.

    Returns:
        ``{'preparation.voxel_size_m': ..., 'network.checkpoint': None, ...}`` for
        ``ropnet_core.registration.config.config_from_dotted`` ('' checkpoint -> None).
    """
    available = set(config_fields)
    kwargs: dict[str, Any] = {}
    for parameter, field_name in REGISTRAR_PARAMETERS.items():
        if field_name in available:
            value = settings.values[parameter]
            kwargs[field_name] = None if parameter == 'checkpoint' and value == '' else value
    return kwargs


def build_registrar(settings: NodeSettings) -> Registrar:
    """The ROPNet ``Registrar`` configured from the node's parameters (loads the network).

    The node and bag replay both build their registrar here, so one parameter file gives the
    same registration in both. With ``registration.compile`` (and a compiler) the network is
    compiled here, before the first frame (:meth:`Registrar.warm_up`).

    Args:
        settings: validated parameters (``checkpoint``, ``device``, ``registration.*``).

    Raises:
        RopnetError: the checkpoint cannot be loaded (``CheckpointError``) or the config is
            invalid (``InputError``).
    """
    from ropnet_core.registration import Registrar
    from ropnet_core.registration.config import config_from_dotted, field_paths

    registrar = Registrar(config_from_dotted(registrar_config_kwargs(settings, field_paths())))
    if registrar.compiled:
        # Compile now: the first frame would otherwise wait for it.
        registrar.warm_up()
    return registrar


class UnavailableRegistrar:
    """Stands in for a registrar that could not be built: refuses every cloud, saying why."""

    def __init__(self, error: BaseException) -> None:
        self.error = error

    def prepare(self, points: Any) -> Any:
        raise RegistrationError(f'no registrar: {self.error}')

    def register(self, source: Any, target: Any, initial: Any = None) -> Any:
        raise RegistrationError(f'no registrar: {self.error}')


def tracker_config(settings: NodeSettings) -> TrackerConfig:
    """The frame tracker's config from the node's ``tracking.*`` parameters (node and replay)."""
    from ropnet_ros.odometry import MapTrackingConfig, TrackerConfig

    values = settings.values
    return TrackerConfig(
        max_invalid_in_row=settings.max_invalid_in_row,
        restart_pose_on_reset=settings.reset_restarts_pose,
        motion_prior=settings.motion_prior,
        deskew=bool(settings.values['deskew.enabled']),
        predict_on_invalid=bool(settings.values['tracking.predict_on_invalid']),
        prediction_decay=float(settings.values['tracking.prediction_decay']),
        remap_degenerate=bool(settings.values['tracking.remap_degenerate']),
        target=str(values['tracking.target']),
        local_map=MapTrackingConfig(
            voxel_size_m=float(values['local_map.voxel_size_m']),
            max_points_per_voxel=int(values['local_map.max_points_per_voxel']),
            radius_m=float(values['local_map.radius_m']),
            min_range_m=float(values['registration.min_range_m']),
            max_correspondence_m=float(values['local_map.max_correspondence_m']),
            min_fitness=float(values['local_map.min_fitness']),
            backend=str(values['local_map.backend']),
            num_threads=int(values['local_map.num_threads']),
        ),
    )
