"""
The walk-through of the README for a ROS 2 workspace, with the real tools, in one domain.

1. ``ros2 launch kc_ros kc_node.launch.py model:=<ROOT>/config/gait2392_lower_calibrated.yaml
   namespace:=s1 use_sim_time:=true`` (the package found through `ros2_tools.make_prefix`);
2. ``kc_bag import ../shared/data/opensim_gait2392_subject01_walk1.trc BAG --model
   config/gait2392_lower_calibrated.yaml``, then ``kc_bag replay BAG --clock --remap
   /markers:=/s1/markers --wait-for-subscribers 1``;
3. while it replays: ``ros2 topic hz /s1/consistent/markers --window 20``, ``ros2 topic echo
   --once /diagnostics`` and ``ros2 param set /s1/kc_node outliers.threshold 0.05``;
4. the node followed the bag's /clock: its outputs carry the bag's stamps and its
   /diagnostics the bag's time (seconds from 0), not the wall clock.

The ``ros2`` commands start (and are seen subscribed) before the replay, which lasts 2.5 s:
each of them waits for discovery. Skipped, with the reason, where the ROS 2 tools of
../shared/ros2 or the trial of ../shared/data are not there.
"""

import os
import re
import signal
import subprocess
import time

import pytest

from kc_ros.io.bagio import BagReader
from kc_ros.ros.conversions import stamp_to_ns
from ros2_tools import Launch, make_prefix, MISSING, new_domain, ros_env, ROOT, Side
from ros2_tools import warm_kernels

pytestmark = [pytest.mark.skipif(MISSING is not None, reason=MISSING or ''),
              pytest.mark.filterwarnings(
                  r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')]

TRIAL = '../shared/data/opensim_gait2392_subject01_walk1.trc'
MODEL = 'config/gait2392_lower_calibrated.yaml'
NODE = '/s1/kc_node'
OUTPUT = '/s1/consistent/markers'


def start(argv, env):
    """A command as a subprocess in the project folder, its output (unbuffered) in a pipe."""
    return subprocess.Popen(argv, env=dict(env, PYTHONUNBUFFERED='1'), cwd=ROOT,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def finish(proc, timeout):
    """Wait up to `timeout` s, then Ctrl-C; return (exit status, output)."""
    try:
        text, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        try:
            text, _ = proc.communicate(timeout=5.0)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            text, _ = proc.communicate()
    return proc.returncode, text


@pytest.mark.skipif(not (ROOT / TRIAL).is_file(),
                    reason=f'the gait trial {TRIAL} (relative to the project) is absent')
def test_walkthrough(tmp_path):
    warm_kernels()
    bag = tmp_path / 'walk1'
    domain = new_domain()
    env = ros_env(domain, make_prefix(tmp_path))
    launch = Launch(['kc_ros', 'kc_node.launch.py', f'model:={ROOT / MODEL}',
                     'namespace:=s1', 'use_sim_time:=true'], env, tmp_path)
    side = Side(domain)
    procs = []
    try:
        imported = subprocess.run(['kc_bag', 'import', TRIAL, str(bag), '--model', MODEL],
                                  cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert imported.returncode == 0, imported.stdout + imported.stderr
        assert '151 frames of 27 markers at 60 Hz' in imported.stdout, imported.stdout
        bag_stamps = [stamp_to_ns(msg.header.stamp)
                      for topic, msg, _, _ in BagReader(bag).messages() if topic == '/markers']
        assert len(bag_stamps) == 151
        sub = side.listen(OUTPUT)
        assert side.spin_until(lambda: sub.get_publisher_count() > 0, 60.0), \
            f'{NODE} did not come up: {launch.output()}'
        hz = start(['ros2', 'topic', 'hz', OUTPUT, '--window', '20', '--spin-time', '3'], env)
        # the type given: echo subscribes at once, without waiting to discover the
        # publisher's type within its spin time (a loaded machine took longer: exit 1)
        echo = start(['ros2', 'topic', 'echo', '--once', '/diagnostics',
                      'diagnostic_msgs/msg/DiagnosticArray', '--no-daemon', '--spin-time', '3'],
                     env)
        param = start(['ros2', 'param', 'set', NODE, 'outliers.threshold', '0.05',
                       '--no-daemon', '--spin-time', '0.5', '--timeout', '60'], env)
        procs += [hz, echo, param]
        # the side, ros2 topic hz; kc_node's /diagnostics reader: ros2 topic echo
        # each ros2 command is a Python start-up plus discovery: seconds on a loaded machine
        subscribed = side.spin_until(lambda: side.node.count_subscribers(OUTPUT) >= 2
                                     and side.node.count_subscribers('/diagnostics') >= 1, 60.0)
        assert subscribed, (
            f'ros2 topic hz or ros2 topic echo did not subscribe within 60 s: '
            f'{side.node.count_subscribers(OUTPUT)} subscribers of {OUTPUT} (2 expected), '
            f"{side.node.count_subscribers('/diagnostics')} of /diagnostics (1 expected); "
            f'exit status of hz {hz.poll()}, of echo {echo.poll()}')
        replay = start(['kc_bag', 'replay', str(bag), '--clock', '--remap',
                        '/markers:=/s1/markers', '--wait-for-subscribers', '1'], env)
        procs.append(replay)
        t0 = time.monotonic()
        side.spin_until(lambda: replay.poll() is not None, 40.0)
        side.spin_until(lambda: time.monotonic() - t0 > 4.0, 4.0)   # the last outputs
        status, text = finish(replay, 5.0)
        assert status == 0, text

        status, text = finish(hz, 0.0)   # Ctrl-C after ~4 s of the replay
        rates = [float(r) for r in re.findall(r'^average rate: ([0-9.]+)$', text, re.M)]
        assert rates and min(rates) > 10.0, text
        status, text = finish(echo, 10.0)   # STALE before the replay, or during it
        assert status == 0, f'no /diagnostics message (status {status}): {text!r}'
        assert re.search(r'^[\s-]*level: .+$', text, re.M), text
        assert re.search(r'^[\s-]*name: .*kc_node.*$', text, re.M), text
        # the node's clock is the bag's (0 before its /clock, then 0 s to 2.5 s), not the
        # wall clock
        sec = int(re.search(r'stamp:\s+sec: (\d+)', text).group(1))
        assert 0 <= sec <= 3, text
        assert finish(param, 10.0) == (0, 'Set parameter successful\n')

        out = [stamp_to_ns(c.header.stamp) for c in side.clouds[OUTPUT]]
        assert set(out) <= set(bag_stamps), sorted(set(out) - set(bag_stamps))[:5]
        assert len(set(out)) >= 0.8 * len(bag_stamps), f'{len(set(out))} outputs of 151'
        assert out == sorted(out)
    finally:
        for proc in procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
        side.close()
        launch.kill()
