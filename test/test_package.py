"""Package-level checks: manifest, colcon install space, ros2-run look-up."""
import os
from pathlib import Path
import re
import subprocess
import sys

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = 'hiflpc_ros'

# executable -> module file that provides its entry point
EXECUTABLES = {
    'plant': 'hiflpc_ros/nodes/plant.py',
    'controller': 'hiflpc_ros/nodes/controller.py',
    'recorder': 'hiflpc_ros/nodes/recorder.py',
    'hiflpc': 'hiflpc_ros/cli.py',
}


def _needs(relpath):
    """xfail while the module behind an executable has not landed yet."""
    return pytest.mark.xfail(not (REPO / relpath).exists(),
                             reason=f'{relpath} not written yet', strict=False)


def _per_executable():
    return [pytest.param(exe, marks=_needs(mod), id=exe)
            for exe, mod in EXECUTABLES.items()]


# Same algorithm as ros2run.api.get_executable_path (via
# ros2pkg.api.get_executable_paths): prefix from the ament index, then the
# executable files under <prefix>/lib/<package> whose basename matches.
ROS2_RUN_LOOKUP = r'''
import os, sys
from ament_index_python.packages import get_package_prefix
package, name = sys.argv[1:3]
prefix = get_package_prefix(package)
base = os.path.join(prefix, 'lib', package)
paths = []
for dirpath, dirnames, filenames in os.walk(base):
    dirnames[:] = [d for d in dirnames if not d.startswith('.')]
    for filename in filenames:
        path = os.path.join(dirpath, filename)
        if os.access(path, os.X_OK):
            paths.append(path)
matches = [p for p in paths if os.path.basename(p) == name]
if len(matches) != 1:
    sys.exit(f'{len(matches)} executables named {name!r} in {base}: {paths}')
print(prefix)
print(matches[0])
'''


def _colcon_executable():
    return Path(sys.executable).parent / 'colcon'


# (a) manifest ---------------------------------------------------------------

def test_package_xml_parses_as_ament_python():
    from catkin_pkg.package import parse_package
    warnings = []
    pkg = parse_package(str(REPO), warnings=warnings)
    pkg.validate(warnings=warnings)
    assert warnings == []
    assert pkg.name == PACKAGE
    assert pkg.package_format == 3
    assert pkg.get_build_type() == 'ament_python'
    assert pkg.licenses == ['Apache-2.0']
    assert pkg.maintainers
    for person in pkg.maintainers:
        assert re.fullmatch(r'[\w.+-]+@[\w-]+(\.[\w-]+)+', person.email or ''), person.email
    exec_deps = {d.name for d in pkg.exec_depends}
    assert {'rclpy', 'std_msgs', 'sensor_msgs', 'rosgraph_msgs', 'diagnostic_msgs'} <= exec_deps


def test_colcon_identifies_ros_ament_python(ros_env):
    # A manifest catkin_pkg rejects (e.g. a bad e-mail) is not an error for
    # colcon: it silently falls back to a plain 'python' package.
    colcon = _colcon_executable()
    assert colcon.exists(), f'{colcon} missing: run `make setup`'
    out = subprocess.run([str(colcon), '--log-base', os.devnull, 'list',
                          '--base-paths', str(REPO)],
                         env=ros_env, cwd=REPO, capture_output=True, text=True,
                         timeout=120, check=True).stdout
    assert re.search(rf'^{PACKAGE}\s+\S+\s+\(ros\.ament_python\)$', out, re.M), out


# (b) install space as `ros2 run` sees it ------------------------------------

def test_ament_index_marker_installed(install_prefix):
    marker = (install_prefix / PACKAGE / 'share' / 'ament_index'
              / 'resource_index' / 'packages' / PACKAGE)
    assert marker.is_file()
    assert (install_prefix / PACKAGE / 'share' / PACKAGE / 'package.xml').is_file()


def test_sourced_install_env(install_env, install_prefix):
    prefix = str(install_prefix / PACKAGE)
    assert prefix in install_env['AMENT_PREFIX_PATH'].split(os.pathsep)
    site = install_prefix / PACKAGE / 'lib' / 'python3.11' / 'site-packages'
    assert str(site) in install_env['PYTHONPATH'].split(os.pathsep)
    assert (site / PACKAGE / '__init__.py').is_file()


@pytest.mark.parametrize('exe', list(EXECUTABLES))
def test_ros2_run_finds_executable(exe, install_env, install_prefix, tmp_path):
    res = subprocess.run([sys.executable, '-c', ROS2_RUN_LOOKUP, PACKAGE, exe],
                         env=install_env, cwd=tmp_path, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    prefix, path = res.stdout.split()
    assert Path(prefix) == install_prefix / PACKAGE
    assert Path(path) == install_prefix / PACKAGE / 'lib' / PACKAGE / exe
    assert os.access(path, os.X_OK)


# (c) the installed executables work -----------------------------------------

@pytest.mark.parametrize('exe', _per_executable())
def test_installed_entry_point_loads_from_install_space(exe, install_env,
                                                        install_prefix, tmp_path):
    # What the installed script does, short of calling main().
    code = (
        'import sys\n'
        'from importlib.metadata import distribution\n'
        'ep, = [e for e in distribution("hiflpc_ros").entry_points\n'
        '       if e.group == "console_scripts" and e.name == sys.argv[1]]\n'
        'main = ep.load()\n'
        'assert callable(main), main\n'
        'print(sys.modules[ep.module].__file__)\n'
    )
    res = subprocess.run([sys.executable, '-c', code, exe], env=install_env,
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert Path(res.stdout.strip()).is_relative_to(install_prefix / PACKAGE)


@_needs(EXECUTABLES['hiflpc'])
def test_installed_hiflpc_help(install_env, install_prefix, tmp_path):
    exe = install_prefix / PACKAGE / 'lib' / PACKAGE / 'hiflpc'
    res = subprocess.run([str(exe), '--help'], env=install_env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.strip()


# (d) the numerical core is ROS-free -----------------------------------------

@_needs('hiflpc_ros/core/__init__.py')
def test_core_does_not_import_rclpy(ros_env, tmp_path):
    code = (
        'import importlib, pkgutil, sys\n'
        'import hiflpc_ros.core as core\n'
        'for m in pkgutil.walk_packages(core.__path__, "hiflpc_ros.core."):\n'
        '    importlib.import_module(m.name)\n'
        'bad = sorted(m for m in sys.modules if m == "rclpy" or m.startswith("rclpy."))\n'
        'assert not bad, bad\n'
    )
    env = {k: v for k, v in ros_env.items() if k != 'PYTHONPATH'}
    res = subprocess.run([sys.executable, '-c', code], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
