"""
The package as a ROS 2 workspace builds it: ``colcon build``, then ``ros2 launch`` from there.

The project's files under git (or the tree without the venv and build folders) are copied
into ``src/kc_ros`` of a fresh workspace; ``colcon build`` must install the executables in
``lib/kc_ros``, the launch and config files in ``share/kc_ros`` and the ament index marker;
then ``source install/local_setup.bash && ros2 launch kc_ros kc_node.launch.py`` starts a
node in a namespace whose outputs are checked. The launch file, the executable and the config
come from the install; the Python modules from this tree (put first on PYTHONPATH): an
installed copy of the modules would compile every numba kernel again on its first start (numba
caches by source path; ``ros2 run kc_ros kc_bag warm`` after a build does it once, about 2
minutes, too long for the suite). Skipped, with the reason, where colcon or the ROS 2 tools of
../shared/ros2 are not installed.
"""

import os
from pathlib import Path
import shutil
import signal
import subprocess

import pytest

from ros2_tools import check_fourbar_outputs, fourbar_markers, MISSING, new_domain, Side
from ros2_tools import warm_kernels

ROOT = Path(__file__).resolve().parents[2]
COLCON = shutil.which('colcon')
START_NS = 1_760_000_000 * 10**9
SKIP_DIRS = {'.venv', 'build', 'install', 'log', 'out', 'ros2_ws', '.git', '__pycache__',
             '.pytest_cache', '.hypothesis'}

pytestmark = [pytest.mark.skipif(MISSING is not None, reason=MISSING or ''),
              pytest.mark.skipif(COLCON is None, reason='colcon is not installed (tools/test.sh '
                                 'adds it from ../shared/ros2)'),
              pytest.mark.filterwarnings(
                  r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')]


def copy_sources(dest):
    """The project's tracked files (all files but the venv and build outputs without git)."""
    try:
        listed = subprocess.run(['git', 'ls-files', '-z'], cwd=ROOT, capture_output=True,
                                check=True, timeout=30).stdout.decode().split('\0')
        files = [f for f in listed if f and (ROOT / f).is_file()]
    except (OSError, subprocess.SubprocessError):
        files = [str(p.relative_to(ROOT)) for p in ROOT.rglob('*') if p.is_file()
                 and not SKIP_DIRS & set(p.relative_to(ROOT).parts)
                 and not p.name.endswith('.egg-info')]
    for name in files:
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, dest / name)


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    ws = tmp_path_factory.mktemp('colcon_ws')
    copy_sources(ws / 'src' / 'kc_ros')
    proc = subprocess.run([COLCON, 'build', '--packages-select', 'kc_ros'], cwd=ws,
                          capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, PYTHONDONTWRITEBYTECODE='1'))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return ws


def test_colcon_build_installs_the_ros_layout(workspace):
    prefix = workspace / 'install' / 'kc_ros'
    for exe in ('kc_node', 'kc_bag'):
        path = prefix / 'lib' / 'kc_ros' / exe
        assert path.is_file() and os.access(path, os.X_OK), path
    share = prefix / 'share' / 'kc_ros'
    for name in ('package.xml', 'launch/kc_node.launch.py', 'launch/kc_subjects.launch.py',
                 'config/kc_node.yaml', 'config/fourbar.yaml'):
        assert (share / name).is_file(), name
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'kc_ros').is_file()
    assert (workspace / 'install' / 'local_setup.bash').is_file()


def test_ros2_launch_from_the_colcon_install(workspace):
    """The installed launch file, executable and config: a namespaced node answers."""
    warm_kernels()
    domain = new_domain()
    share = workspace / 'install' / 'kc_ros' / 'share' / 'kc_ros'
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    script = (f'source "{workspace}/install/local_setup.bash" && '
              f'export PYTHONPATH="{ROOT}:$PYTHONPATH" && '
              f'echo "prefix=$(ros2 pkg prefix kc_ros)" && '
              f'exec ros2 launch kc_ros kc_node.launch.py namespace:=s1 '
              f'model:="{share}/config/fourbar.yaml"')
    log = workspace / 'launch.log'
    with open(log, 'w') as out:
        proc = subprocess.Popen(['bash', '-c', script], cwd=workspace, env=env,
                                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    side = Side(domain)
    try:
        stamps = side.stream(['/s1'], fourbar_markers(), START_NS, timeout=60.0)
        check_fourbar_outputs(side.clouds['/s1/consistent/markers'], stamps, START_NS)
        proc.send_signal(signal.SIGINT)
        status = proc.wait(timeout=30)
    finally:
        side.close()
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout=30)
    output = log.read_text()
    assert f'prefix={workspace}/install/kc_ros' in output, output
    assert status == 0, output
    assert 'process has finished cleanly' in output, output
