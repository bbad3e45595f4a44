"""Install ropnet_ros: an ament_python package for colcon and a pip package from one file."""

from __future__ import annotations

from glob import glob

from setuptools import find_packages, setup

PACKAGE_NAME = 'ropnet_ros'

data_files = [
    ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE_NAME}']),
    (f'share/{PACKAGE_NAME}', ['package.xml']),
]
config_files = sorted(glob('config/*.yaml'))
if config_files:
    data_files.append((f'share/{PACKAGE_NAME}/config', config_files))
# ros2 launch ropnet_ros register.launch.py; rviz2 -d share/ropnet_ros/rviz/register.rviz
for folder, pattern in (('launch', '*.launch.py'), ('rviz', '*.rviz')):
    files = sorted(glob(f'{folder}/{pattern}'))
    if files:
        data_files.append((f'share/{PACKAGE_NAME}/{folder}', files))

setup(
    name=PACKAGE_NAME,
    version='0.1.0',
    description='ROPNet point cloud registration (partial-to-partial) with a ROS 2 Jazzy node',
    license='Apache-2.0',
    python_requires='>=3.10',
    packages=find_packages(exclude=['test', 'test.*']),
    # The packaged default checkpoint and its model card; the folder is not a Python package.
    package_data={'ropnet_core': ['weights/*.pt', 'weights/*.md', 'weights/*.json']},
    data_files=data_files,
    install_requires=[
        'torch==2.13.0',
        'numpy',
        'scipy',
        'h5py',
        'pyyaml',
        'tqdm',
        'matplotlib',
        'rosbags',
        'pypcd4',
    ],
    extras_require={
        # rclpy and the message packages as PyPI wheels, for use without an apt ROS install.
        'ros': ['ros-jazzy-rclpy[fastrtps]==7.1.6', 'ros-jazzy-common-interfaces==5.3.6'],
        # TensorBoard event files from ropnet-train (skipped with a warning without it).
        'train': ['tensorboard'],
        # The local map's small_gicp backend (tracking.target local_map; numpy without it).
        'lidar': ['small_gicp'],
        # colcon builds the package in the packaging test; the training tests check TensorBoard.
        'test': [
            'pytest',
            'hypothesis',
            'colcon-common-extensions',
            'tensorboard',
            'ruff==0.17.8',
        ],
        'benchmark': ['open3d', 'small_gicp', 'kiss-icp', 'evo'],
    },
    zip_safe=True,
    entry_points={
        'console_scripts': [
            'register_node = ropnet_ros.register_node:main',
            'bag_replay = ropnet_ros.replay:main',
            'ropnet-replay = ropnet_ros.replay:main',
            'ropnet-simulate = ropnet_ros.simulate:main',
            'ropnet-train = ropnet_core.training.cli:main',
            'ropnet-eval = ropnet_core.evaluate:main',
            'ropnet-register = ropnet_core.register_files:main',
            'ropnet-make-pairs = ropnet_core.data.pairs:main',
            'ropnet-make-dataset = ropnet_core.data.procedural:main',
            'ropnet-demo = ropnet_ros.demo:main',
        ],
    },
)
