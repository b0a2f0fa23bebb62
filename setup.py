"""Build script for the hiflpc_ros ament_python package.

Used both by ``pip install -e .`` (the venv, for the ``hiflpc`` CLI and the
tests) and by ``colcon build`` (the install space that ``ros2 run`` uses).
"""
from glob import glob
import os

from setuptools import find_packages, setup

package_name = 'hiflpc_ros'
here = os.path.dirname(os.path.abspath(__file__))


def _rel_glob(pattern):
    """Files matching ``pattern`` relative to this file, sorted, files only."""
    return sorted(
        os.path.relpath(p, here)
        for p in glob(os.path.join(here, pattern))
        if os.path.isfile(p)
    )


package_data = {}
if os.path.isdir(os.path.join(here, package_name, 'data')):
    package_data[package_name] = ['data/*']

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    package_data=package_data,
    include_package_data=bool(package_data),
    data_files=[
        ('share/ament_index/resource_index/packages',
            ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', _rel_glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='HIFLPC maintainers',
    maintainer_email='hiflpc-maintainers@example.com',
    description='ROS 2 emulator of the propane HIFLPC free-piston compressor',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'plant = hiflpc_ros.nodes.plant:main',
            'controller = hiflpc_ros.nodes.controller:main',
            'recorder = hiflpc_ros.nodes.recorder:main',
            'monitor = hiflpc_ros.nodes.monitor:main',
            'hiflpc = hiflpc_ros.cli:main',
        ],
    },
)
