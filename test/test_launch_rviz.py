"""The launch file parses and names only the node's parameters; the RViz file shows its topics.

``launch`` and ``launch_ros`` are not needed: the launch file is read as Python source (ast).
"""

from __future__ import annotations

import ast
from pathlib import Path

import yaml

from ropnet_ros.params import SPECS
from ropnet_ros.replay import load_parameters

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / 'launch' / 'register.launch.py'
RVIZ = ROOT / 'rviz' / 'register.rviz'
NODE_TOPICS = {
    '/register_node/overlap_cloud',
    '/register_node/path',
    '/register_node/odometry',
    '/register_node/relative_transform',
}


def _presets(tree: ast.Module) -> dict[str, str]:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == 'PRESETS' for t in node.targets
        ):
            return ast.literal_eval(node.value)
    raise AssertionError('no PRESETS in the launch file')


def test_launch_file_parses_and_names_schema_parameters() -> None:
    tree = ast.parse(LAUNCH.read_text(encoding='utf-8'), filename=str(LAUNCH))
    compile(tree, str(LAUNCH), 'exec')
    functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in functions
    presets = _presets(tree)
    assert {'default', 'lidar', 'depth_camera'} <= set(presets)
    assert presets['default'] == ''
    for name, file_name in presets.items():
        if file_name:
            # Read as the node and replay read it: every name is a schema parameter.
            settings = load_parameters(ROOT / 'config' / file_name)
            assert settings.values, name
    # Every other string key of a dict literal (the frames) is a parameter too.
    keys = {
        key.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Dict)
        for key in node.keys
        if isinstance(key, ast.Constant) and isinstance(key.value, str)
    }
    assert keys - set(presets) <= set(SPECS), keys - set(presets) - set(SPECS)
    source = LAUNCH.read_text(encoding='utf-8')
    assert "'config', PRESETS[preset]" in source  # the preset file goes on top
    assert "('points', LaunchConfiguration('points'))" in source  # the topic remap
    assert "'register_node.yaml'" in source and "'register.rviz'" in source


def test_presets_set_their_parameters_on_the_defaults() -> None:
    lidar = load_parameters(ROOT / 'config' / 'lidar.yaml').values
    assert lidar['tracking.target'] == 'local_map' and lidar['deskew.enabled'] is True
    depth = load_parameters(ROOT / 'config' / 'depth_camera.yaml').values
    assert depth['tracking.target'] == 'local_map' and depth['local_map.voxel_size_m'] < 0.1
    for values in (lidar, depth):
        # A preset file names only what it changes: the rest stays at the defaults.
        assert values['odom_frame'] == SPECS['odom_frame'].default
    for file_name in ('lidar.yaml', 'depth_camera.yaml'):
        document = yaml.safe_load((ROOT / 'config' / file_name).read_text(encoding='utf-8'))
        assert set(document) == {'register_node'}


def test_rviz_file_is_yaml_naming_the_node_topics() -> None:
    config = yaml.safe_load(RVIZ.read_text(encoding='utf-8'))
    manager = config['Visualization Manager']
    displays = {display['Class']: display for display in manager['Displays']}
    assert {
        'rviz_default_plugins/PointCloud2',
        'rviz_default_plugins/Path',
        'rviz_default_plugins/TF',
    } <= set(displays)
    topics = {d['Topic']['Value'] for d in manager['Displays'] if 'Topic' in d}
    assert topics and topics <= NODE_TOPICS
    assert {'/register_node/overlap_cloud', '/register_node/path'} <= topics
    # Coloured by the overlap cloud's packed rgb field.
    assert displays['rviz_default_plugins/PointCloud2']['Color Transformer'] == 'RGB8'
    assert manager['Global Options']['Fixed Frame'] == SPECS['odom_frame'].default


def test_setup_installs_launch_and_rviz() -> None:
    source = (ROOT / 'setup.py').read_text(encoding='utf-8')
    assert "('launch', '*.launch.py')" in source and "('rviz', '*.rviz')" in source
