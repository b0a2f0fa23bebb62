"""Shared pytest fixtures for hiflpc_ros.

ROS isolation: every test session uses one ROS_DOMAIN_ID (the one given in
the environment, e.g. by `make test`, or else one derived from the PID in
1..101) and localhost-only discovery (ROS_AUTOMATIC_DISCOVERY_RANGE, the
kilted setting; ROS_LOCALHOST_ONLY is gone). Both are also put into this
process's environment, so nodes created in-process are isolated too.
"""
import os
from pathlib import Path
import subprocess

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGE = 'hiflpc_ros'

os.environ['ROS_DOMAIN_ID'] = (os.environ.get('ROS_DOMAIN_ID')
                               or str(os.getpid() % 101 + 1))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'


# --- fixtures below are shared; append, do not reorder ---

@pytest.fixture(scope='session')
def repo_root():
    """Absolute path of the repository (the work tree under test)."""
    return REPO_ROOT


@pytest.fixture(scope='session')
def ros_env():
    """Environment for ROS subprocesses: os.environ + this session's domain."""
    env = os.environ.copy()
    env['ROS_DOMAIN_ID'] = os.environ['ROS_DOMAIN_ID']
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    return env


def install_base():
    """The colcon install space of this venv's ROS 2 distribution: <repo>/install (Jazzy) or
    <repo>/install-kilted (`make setup ROS_DISTRO=kilted`); `make test` says which in
    HIFLPC_INSTALL_BASE."""
    given = os.environ.get('HIFLPC_INSTALL_BASE')
    if given:
        return Path(given)
    from hiflpc_ros.io.distro import ros_distro
    d = ros_distro()
    return REPO_ROOT / ('install' if d == 'jazzy' else f'install-{d}')


@pytest.fixture(scope='session')
def install_prefix():
    """Absolute path of the colcon install space (`install_base()`)."""
    prefix = install_base()
    if not (prefix / PACKAGE).is_dir():
        pytest.fail(f'no colcon install space at {prefix}: run `make setup`')
    return prefix


@pytest.fixture(scope='session')
def install_env(ros_env, install_prefix):
    """ros_env after `source install/setup.bash`, as in a user's shell.

    Gives AMENT_PREFIX_PATH=<install>/hiflpc_ros and PYTHONPATH=<install>/
    hiflpc_ros/lib/python3.11/site-packages, so `ros2 run`-style look-ups and
    the installed executables use the install space, not the work tree. The
    ROS wheels' bootstrap guard is dropped so that executables started with
    it bootstrap LD_LIBRARY_PATH themselves, as from a fresh shell.
    """
    base = {k: v for k, v in ros_env.items()
            if k not in ('AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH', 'PYTHONPATH',
                         '_ROS_WHEELS_BOOTSTRAP_COMPLETE')}
    setup = install_prefix / 'setup.bash'
    shell = 'bash'
    if not setup.exists():
        setup, shell = install_prefix / 'setup.sh', 'sh'
    out = subprocess.run(
        [shell, '-c', '. "$0" >/dev/null && env -0', str(setup)],
        env=base, check=True, capture_output=True, timeout=60).stdout
    env = dict(item.split('=', 1) for item in out.decode().split('\0') if '=' in item)
    for key in ('_ROS_WHEELS_BOOTSTRAP_COMPLETE', '_', 'SHLVL', 'OLDPWD'):
        env.pop(key, None)
    return env
