"""Package-level checks: manifest, colcon install space, ros2-run look-up."""
import os
from pathlib import Path
import re
import subprocess
import sys

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = 'hiflpc_ros'

# executable -> module file that provides its entry point (every one must exist: a deleted
# module fails these tests)
EXECUTABLES = {
    'plant': 'hiflpc_ros/nodes/plant.py',
    'controller': 'hiflpc_ros/nodes/controller.py',
    'recorder': 'hiflpc_ros/nodes/recorder.py',
    'monitor': 'hiflpc_ros/nodes/monitor.py',
    'hiflpc': 'hiflpc_ros/cli.py',
}

# `hiflpc`'s subcommands (hiflpc_ros/cli.py SUBCOMMANDS), in the order `hiflpc --help` lists
# them
SUBCOMMANDS = ('simulate', 'demo', 'record', 'export', 'bag', 'diagnose', 'monitor', 'play',
               'study')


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

@pytest.mark.parametrize('exe', list(EXECUTABLES))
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
    site = install_prefix / PACKAGE / 'lib' / 'python3.11' / 'site-packages'
    assert Path(res.stdout.strip()).relative_to(site) == Path(EXECUTABLES[exe])


# Each subcommand's own --help, through the installed package (argparse exits 0 after it).
SUB_HELP = r'''
import contextlib, io, sys
from hiflpc_ros.cli import main
for name in sys.argv[1:]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            main([name, "--help"])
            rc = "returned"
        except SystemExit as exc:
            rc = exc.code
    print(f"{name}\t{rc}\t{out.getvalue().splitlines()[0]}")
'''


def test_installed_hiflpc_help(install_env, install_prefix, tmp_path):
    exe = install_prefix / PACKAGE / 'lib' / PACKAGE / 'hiflpc'
    res = subprocess.run([str(exe), '--help'], env=install_env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.startswith('usage: hiflpc ')
    # the subcommand list: four-space indented `name  help`, the help wrapped by argparse
    listed = {}
    for line in res.stdout.splitlines():
        if m := re.match(r'^    (\w+)\s+(.*)$', line):
            name = m.group(1)
            listed[name] = m.group(2)
        elif re.match(r'^ {6,}\S', line) and listed:
            listed[name] += ' ' + line.strip()
    assert tuple(listed) == SUBCOMMANDS, res.stdout
    assert all(len(text.split()) >= 3 for text in listed.values()), listed   # each explained
    # and every subcommand's module loads and gives its own usage
    res = subprocess.run([sys.executable, '-c', SUB_HELP, *SUBCOMMANDS], env=install_env,
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    rows = [line.split('\t') for line in res.stdout.splitlines()]
    assert [r[0] for r in rows] == list(SUBCOMMANDS)
    for name, rc, usage in rows:
        assert rc == '0' and usage.startswith(f'usage: hiflpc {name} '), (name, rc, usage)
