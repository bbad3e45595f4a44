"""The ament_python package: manifest, setup files, entry points, and a real ``colcon build``."""

from __future__ import annotations

import ast
import configparser
import importlib
import importlib.util
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

PACKAGE = 'ropnet_ros'
ROS_EXEC_DEPENDS = (
    'rclpy',
    'sensor_msgs',
    'geometry_msgs',
    'nav_msgs',
    'std_msgs',
    'std_srvs',
    'diagnostic_msgs',
    'tf2_ros',
)
# Top-level folders that are never part of the package sources.
NOT_SOURCES = {
    '.git',
    '.venv',
    'build',
    'install',
    'log',
    'runs',
    'data',
    '.pytest_cache',
    '.ruff_cache',
}
BUILD_TIMEOUT_S = 300


def console_scripts(setup_py: Path) -> dict[str, str]:
    """``name -> 'module:function'`` of the console_scripts literal in ``setup.py``.

    Read from the syntax tree, so the test sees what setup.py declares, not a stale install.
    """
    for node in ast.walk(ast.parse(setup_py.read_text())):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == 'console_scripts':
                    entries = ast.literal_eval(value)
                    return dict(
                        (part.strip() for part in entry.split('=', 1)) for entry in entries
                    )
    raise AssertionError('setup.py declares no console_scripts')


def module_exists(module: str) -> bool:
    """True when ``module`` can be found (its parent packages are imported to look)."""
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def copy_sources(repo_root: Path, destination: Path) -> None:
    """Copy the package sources of ``repo_root`` into ``destination``.

    In a git work tree these are the tracked files and the untracked ones git does not ignore;
    elsewhere the whole tree without the folders in ``NOT_SOURCES`` and Python caches.
    """
    git_command = ['git', 'ls-files', '--cached', '--others', '--exclude-standard', '-z']
    listed = None
    if shutil.which('git'):
        listed = subprocess.run(git_command, cwd=repo_root, capture_output=True, check=False)
    if listed is not None and listed.returncode == 0:
        for name in filter(None, listed.stdout.decode().split('\0')):
            source = repo_root / name
            if source.is_file():
                (destination / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(source, destination / name)
        return

    def ignore(folder: str, names: list[str]) -> set[str]:
        at_root = Path(folder) == repo_root
        return {
            n
            for n in names
            if (at_root and n in NOT_SOURCES) or n == '__pycache__' or n.endswith('.egg-info')
        }

    shutil.copytree(repo_root, destination, ignore=ignore, dirs_exist_ok=True)


@pytest.fixture(scope='module')
def manifest(repo_root: Path) -> ET.Element:
    """The root element of ``package.xml``."""
    return ET.parse(repo_root / 'package.xml').getroot()


def test_package_xml_is_format_3_ament_python(manifest: ET.Element) -> None:
    assert manifest.tag == 'package'
    assert manifest.get('format') == '3'
    assert manifest.findtext('name') == PACKAGE
    assert manifest.findtext('version') == '0.1.0'
    assert manifest.findtext('license') == 'Apache-2.0'
    assert manifest.find('maintainer').get('email')
    assert manifest.findtext('export/build_type') == 'ament_python'


def test_package_xml_declares_ros_and_python_dependencies(manifest: ET.Element) -> None:
    exec_depends = {e.text for e in manifest.findall('exec_depend')}
    missing = set(ROS_EXEC_DEPENDS) - exec_depends
    assert not missing, f'package.xml lacks exec_depend {sorted(missing)}'
    assert {'python3-numpy', 'python3-scipy', 'python3-pytorch-pip'} <= exec_depends
    assert 'python3-pytest' in {e.text for e in manifest.findall('test_depend')}


def test_package_xml_is_valid_for_ros_tools(repo_root: Path) -> None:
    package_module = pytest.importorskip('catkin_pkg.package')
    warnings: list[str] = []
    package = package_module.parse_package(str(repo_root / 'package.xml'), warnings=warnings)
    package.validate(warnings=warnings)
    assert package.name == PACKAGE
    assert not warnings, warnings


def test_package_version_matches_setup_and_modules(repo_root: Path, manifest: ET.Element) -> None:
    import ropnet_core
    import ropnet_ros

    setup_source = (repo_root / 'setup.py').read_text()
    assert f"version='{manifest.findtext('version')}'" in setup_source
    assert ropnet_core.__version__ == ropnet_ros.__version__ == manifest.findtext('version')


def test_setup_cfg_installs_scripts_where_ros2_run_looks(repo_root: Path) -> None:
    config = configparser.ConfigParser(interpolation=None)
    config.read(repo_root / 'setup.cfg')
    assert config.get('develop', 'script_dir') == f'$base/lib/{PACKAGE}'
    assert config.get('install', 'install_scripts') == f'$base/lib/{PACKAGE}'


def test_ament_index_marker_exists(repo_root: Path) -> None:
    assert (repo_root / 'resource' / PACKAGE).is_file()


def test_console_scripts_declared(repo_root: Path) -> None:
    scripts = console_scripts(repo_root / 'setup.py')
    assert scripts['register_node'] == 'ropnet_ros.register_node:main'
    assert scripts['ropnet-demo'] == 'ropnet_ros.demo:main'
    assert {
        'bag_replay',
        'ropnet-replay',
        'ropnet-simulate',
        'ropnet-train',
        'ropnet-eval',
        'ropnet-make-pairs',
        'ropnet-make-dataset',
    } <= set(scripts)


def test_console_scripts_point_at_callables(repo_root: Path) -> None:
    scripts = console_scripts(repo_root / 'setup.py')
    missing = sorted(
        f'{name} ({target.split(":")[0]})'
        for name, target in scripts.items()
        if not module_exists(target.split(':')[0])
    )
    assert not missing, 'console scripts whose module is missing: ' + ', '.join(missing)
    for name, target in scripts.items():
        module_name, function_name = target.split(':')
        function = getattr(importlib.import_module(module_name), function_name, None)
        assert callable(function), f'console script {name}: {target} is not a callable'


def test_every_module_of_the_packages_imports(repo_root: Path) -> None:
    """Each module of the two packages is found and imports (none missing, none broken)."""
    names = sorted(
        '.'.join(path.relative_to(repo_root).with_suffix('').parts).removesuffix('.__init__')
        for package in ('ropnet_core', PACKAGE)
        for path in (repo_root / package).rglob('*.py')
    )
    assert {'ropnet_core', PACKAGE, f'{PACKAGE}.register_node', f'{PACKAGE}.params'} <= set(names)
    # register_node imports rclpy; the ros extra installs it, so it must import here too.
    broken = []
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError as err:
            broken.append(f'{name}: {err}')
    assert not broken, 'modules that do not import:\n' + '\n'.join(broken)


@pytest.mark.slow
def test_colcon_build_installs_the_node(repo_root: Path, tmp_path: Path) -> None:
    colcon = Path(sys.executable).with_name('colcon')
    if not colcon.exists():
        pytest.skip(f'colcon is not installed next to {sys.executable} (pip install -e .[test])')
    source = tmp_path / 'src' / PACKAGE
    copy_sources(repo_root, source)
    env = {**os.environ, 'COLCON_HOME': str(tmp_path / 'colcon_home')}

    build_command = [str(colcon), 'build', '--event-handlers', 'console_direct-']
    build = subprocess.run(
        build_command,
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=BUILD_TIMEOUT_S,
        check=False,
    )
    assert build.returncode == 0, f'colcon build failed:\n{build.stdout}\n{build.stderr}'
    prefix = tmp_path / 'install' / PACKAGE
    node = prefix / 'lib' / PACKAGE / 'register_node'
    assert node.is_file(), f'{node} missing; colcon output:\n{build.stdout}'
    assert os.access(node, os.X_OK)
    assert (prefix / 'share' / PACKAGE / 'package.xml').is_file()
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()
    # Whatever checkpoint, model card and YAML configs the tree holds are installed with it.
    site_packages = next((prefix / 'lib').glob('python3*/site-packages'))
    for pattern in ('*.pt', '*.md', '*.json'):
        for weights in (repo_root / 'ropnet_core' / 'weights').glob(pattern):
            assert (site_packages / 'ropnet_core' / 'weights' / weights.name).is_file()
    for config in (repo_root / 'config').glob('*.yaml'):
        assert (prefix / 'share' / PACKAGE / 'config' / config.name).is_file()

    assert (repo_root / PACKAGE / 'register_node.py').is_file(), (
        f'{PACKAGE}/register_node.py missing'
    )
    run = subprocess.run(
        ['bash', '-c', f'source install/setup.bash && "{node}" --help'],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert run.returncode == 0, f'register_node --help failed:\n{run.stdout}\n{run.stderr}'
    assert 'register_node' in run.stdout + run.stderr
