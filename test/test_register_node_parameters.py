"""In-process tests of register_node's parameters: descriptors, refused values, the YAML
and the registrar config they map to, the default registrar built from them, and the entry
point.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import rclpy
from icp_double import IcpRegistrar
from node_harness import Harness, RecordingBroadcaster, cloud_msg, scene_frames
from rclpy.context import Context
from rclpy.parameter import Parameter

from ropnet_ros.errors import ParameterError
from ropnet_ros.odometry import TrackStatus
from ropnet_ros.params import (
    PARAMETERS,
    REGISTRAR_PARAMETERS,
    NodeSettings,
    nested_defaults,
    registrar_config_kwargs,
)
from ropnet_ros.pointcloud2 import cloud_to_structured
from ropnet_ros.register_node import RegisterNode, main


def test_invalid_parameters_rejected(
    make_harness: Callable[..., Harness], context: Context
) -> None:
    harness = make_harness()
    node = harness.node
    cases = {
        'tracking.max_invalid_in_row': (0, 'out of range'),
        'covariance.position_m2': (-1.0, 'out of range'),
        'base_frame': ('odom', 'base_frame must differ from odom_frame'),
        'registration.voxel_size_m': (0.5, 'read-only'),
        'publish_tf': (3, 'Wrong parameter type'),
    }
    for name, (value, reason) in cases.items():
        (result,) = node.set_parameters([Parameter(name, value=value)])
        assert not result.successful, name
        assert reason in result.reason, (name, result.reason)
    assert node.settings.max_invalid_in_row == 5

    (result,) = node.set_parameters([Parameter('tracking.max_invalid_in_row', value=2)])
    assert result.successful
    assert node.tracker.config.max_invalid_in_row == 2
    node.set_parameters(
        [Parameter('odom_frame', value='map'), Parameter('base_frame', value='base_link')]
    )
    node.process_cloud(cloud_msg(np.random.default_rng(4).normal(size=(30, 3)), 10**9))
    harness.wait_until(lambda: len(harness.odometry) == 1)
    assert harness.odometry[0].header.frame_id == 'map'
    assert harness.odometry[0].child_frame_id == 'base_link'

    with pytest.raises(ParameterError, match=r"qos.reliability must be one of \['best_effort'"):
        RegisterNode(
            IcpRegistrar(),
            context=context,
            namespace='/bad1',
            parameter_overrides=[Parameter('qos.reliability', value='sometimes')],
        )
    with pytest.raises(ParameterError, match='registration.min_fitness'):
        RegisterNode(
            IcpRegistrar(),
            context=context,
            namespace='/bad2',
            parameter_overrides=[Parameter('registration.min_fitness', value=2.0)],
        )
    with pytest.raises(ParameterError, match="device must be 'cpu', 'cuda' or 'cuda:N'"):
        RegisterNode(
            IcpRegistrar(),
            context=context,
            namespace='/bad3',
            parameter_overrides=[Parameter('device', value='tpu')],
        )


def test_parameter_descriptors(make_harness: Callable[..., Harness]) -> None:
    node = make_harness().node
    descriptors = {spec.name: node.describe_parameter(spec.name) for spec in PARAMETERS}
    assert descriptors['checkpoint'].read_only and descriptors['qos.depth'].read_only
    assert not descriptors['odom_frame'].read_only
    assert descriptors['registration.min_fitness'].floating_point_range[0].to_value == 1.0
    assert descriptors['tracking.max_invalid_in_row'].integer_range[0].from_value == 1
    assert all(d.description for d in descriptors.values())


def test_help_exits_zero_without_ros(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(['register_node', '--help'])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith('usage: register_node')
    assert 'registration.voxel_size_m' in out and 'tracking.max_invalid_in_row' in out
    assert not rclpy.ok()


def test_main_reports_bad_parameter() -> None:
    code = main(['register_node', '--ros-args', '-p', 'qos.reliability:=sometimes'])
    assert code == 1
    assert not rclpy.ok()


def test_yaml_matches_schema(repo_root: Any) -> None:
    from rclpy.parameter import parameter_dict_from_yaml_file, parameter_value_to_python

    path = repo_root / 'config' / 'register_node.yaml'
    loaded = parameter_dict_from_yaml_file(str(path), target_nodes=['register_node'])
    values = {name: parameter_value_to_python(p.value) for name, p in loaded.items()}
    assert values == {spec.name: spec.default for spec in PARAMETERS}
    assert set(nested_defaults()) == {
        'checkpoint',
        'checkpoint_retry_s',
        'device',
        'odom_frame',
        'base_frame',
        'publish_tf',
        'publish_overlap_cloud',
        'frames',
        'qos',
        'registration',
        'tracking',
        'local_map',
        'deskew',
        'path',
        'covariance',
        'diagnostics',
    }
    NodeSettings.from_values(values)


def test_registrar_config_mapping() -> None:
    settings = NodeSettings.from_values({'registration.voxel_size_m': 0.25, 'device': 'cuda:1'})
    kwargs = registrar_config_kwargs(
        settings,
        ['preparation.voxel_size_m', 'network.device', 'network.checkpoint', 'other.field'],
    )
    assert kwargs == {
        'preparation.voxel_size_m': 0.25,
        'network.device': 'cuda:1',
        'network.checkpoint': None,
    }


def test_parameter_defaults_match_registrar_config() -> None:
    from ropnet_core.registration import RegistrarConfig
    from ropnet_core.registration.config import field_paths

    config = RegistrarConfig()
    kwargs = registrar_config_kwargs(NodeSettings.from_values({}), field_paths())
    assert set(kwargs) == set(REGISTRAR_PARAMETERS.values())
    for name, value in kwargs.items():
        section, leaf = name.split('.')
        expected = getattr(getattr(config, section), leaf)
        # The config's None and the parameter's 0 both mean 'auto'.
        if name == 'preparation.voxel_size_m':
            assert value == 0.0 and expected in (None, 0.0)
        else:
            assert value == expected, name


@pytest.mark.parametrize('compiler', [True, False])
def test_registration_compile_compiles_before_the_first_frame(
    context: Context, tmp_path: Any, monkeypatch: pytest.MonkeyPatch, compiler: bool
) -> None:
    import torch

    from ropnet_core.checkpoint import save_checkpoint
    from ropnet_core.config import ModelConfig
    from ropnet_core.model import ROPNet
    from ropnet_core.registration import Registrar
    from ropnet_core.registration import network as network_module

    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / 'random.pt', ROPNet(ModelConfig()))
    warmed: list[int] = []
    # Compilation itself is tested in test_registrar; here: the node asks for it and warms up.
    monkeypatch.setattr(network_module, 'compile_network', lambda model, device: compiler)
    monkeypatch.setattr(
        Registrar,
        'warm_up',
        lambda self: warmed.append(self.config.preparation.num_points) or 0.0,
    )
    node = RegisterNode(
        context=context,
        namespace=f'/compile{int(compiler)}',
        tf_broadcaster=RecordingBroadcaster(),
        parameter_overrides=[
            Parameter('checkpoint', value=str(checkpoint)),
            Parameter('registration.compile', value=True),
        ],
    )
    try:
        assert node.tracker.registrar.config.network.compile is True
        assert node.tracker.registrar.compiled is compiler
        assert warmed == ([717] if compiler else [])
    finally:
        node.destroy_node()


def test_default_registrar_built_from_parameters(context: Context, tmp_path: Any) -> None:
    import torch

    from ropnet_core.checkpoint import save_checkpoint
    from ropnet_core.config import ModelConfig
    from ropnet_core.model import ROPNet

    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / 'random.pt', ROPNet(ModelConfig()))
    overrides = {
        'checkpoint': str(checkpoint),
        'registration.num_points': 128,
        'registration.max_dense_points': 1500,
        'registration.min_fitness': 0.0,
        'registration.voxel_size_m': 0.2,
    }
    node = RegisterNode(
        context=context,
        namespace='/real',
        tf_broadcaster=RecordingBroadcaster(),
        parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
    )
    harness = Harness(context, node)
    try:
        config = node.tracker.registrar.config
        assert (
            config.network.checkpoint,
            config.preparation.num_points,
            config.preparation.voxel_size_m,
        ) == (str(checkpoint), 128, 0.2)
        frames, _ = scene_frames(2)
        results = [node.process_cloud(cloud_msg(f, (i + 1) * 10**8)) for i, f in enumerate(frames)]
        assert results[0].status is TrackStatus.FIRST
        assert results[1].status is TrackStatus.OK
        harness.wait_until(lambda: len(harness.overlap) == 1)
        cloud = cloud_to_structured(harness.overlap[0])
        assert cloud.shape == (frames[1].shape[0],)
        assert 0.0 <= cloud['overlap'].min() and cloud['overlap'].max() <= 1.0
        assert 0 < int(cloud['representative'].sum()) <= 128
    finally:
        harness.close()
