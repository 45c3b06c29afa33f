"""
Signals during a kc_bag verb: the output being written is discarded, the status is 128 + N.

``kc_bag process`` runs as a user runs it (``python -m kc_ros.bag``) on a long four-bar
bag; SIGTERM, SIGINT or SIGHUP arrives while its temporary output exists: the exit status
is 143, 130 or 129, no temporary is left and the existing output is untouched. The same
for ``calibrate``, signalled while it writes the model file (its ``fsync`` is slowed down
to leave time for the signal). After SIGKILL (nothing can clean up) the next run of the
same output removes the stale temporary.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from std_msgs.msg import Header
import yaml

from kc_ros.bag import main
from kc_ros.core.atomic import PARTIAL_SUFFIX
from kc_ros.core.model import model_from_dict
from kc_ros.io.bagio import BagReader, BagWriter
from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns
from kc_ros.studies.synthetic import chain_model_dict, chain_motion

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / 'config' / 'kc_node.yaml'
SIGNALS = {'SIGTERM': 143, 'SIGINT': 130, 'SIGHUP': 129}
# calibrate, with the fsync of the output slowed: a signal lands while the temporary is open
SLOW_FSYNC = ('import os, sys, time\n'
              'real = os.fsync\n'
              'def slow(fd):\n'
              '    print("fsync", flush=True)\n'
              '    time.sleep(30)\n'
              '    real(fd)\n'
              'os.fsync = slow\n'
              'from kc_ros.bag.cli import main\n'
              'sys.exit(main(sys.argv[1:]))\n')


def env():
    return dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))


def temporaries(directory):
    return sorted(p.name for p in Path(directory).iterdir()
                  if p.name.endswith(PARTIAL_SUFFIX) or p.name.endswith('.partial'))


def wait_for(condition, proc, what, timeout=60.0):
    deadline = time.monotonic() + timeout
    while not condition():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f'exited ({proc.returncode}) before {what}: {out} {err}')
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f'no {what} within {timeout} s')
        time.sleep(0.01)


@pytest.fixture(scope='module')
def long_bag(tmp_path_factory):
    """A four-bar bag long enough (60 s, 6 001 frames) that `process` runs for seconds."""
    path = tmp_path_factory.mktemp('signals') / 'long.mcap'
    assert main(['fourbar', str(path), '--noise', 'gaussian', '--duration', '60']) == 0
    return path


def start_process(long_bag, out):
    # --views: the per-message path (about 1 300 frames/s, seconds for this bag); the block
    # path (about 20 000 frames/s) could finish the bag before the signal comes
    return subprocess.Popen(
        [sys.executable, '-m', 'kc_ros.bag', 'process', str(long_bag), str(out), '--params',
         str(PARAMS), '--force', '--views'], env=env(), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize('name', SIGNALS)
def test_signal_during_process(name, long_bag, tmp_path):
    out = tmp_path / 'out.mcap'
    out.write_bytes(b'the previous output')
    proc = start_process(long_bag, out)
    wait_for(lambda: temporaries(tmp_path), proc, 'a temporary output')
    proc.send_signal(getattr(signal, name))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == SIGNALS[name], err
    assert f'interrupted ({name})' in err
    assert temporaries(tmp_path) == []
    assert out.read_bytes() == b'the previous output'


@pytest.fixture(scope='module')
def static_trial(tmp_path_factory):
    d = tmp_path_factory.mktemp('calibrate')
    chain = chain_model_dict(n_bodies=2)
    model_file = d / 'chain.yaml'
    model_file.write_text(yaml.safe_dump(chain))
    markers, _ = chain_motion(np.arange(0.0, 0.5, 0.01), n_bodies=2)
    bag = d / 'static.mcap'
    with BagWriter(bag) as w:
        w.add_topic('/markers', 'sensor_msgs/msg/PointCloud2', metadata={
            'kc_ros.marker_names': ','.join(model_from_dict(chain).marker_names)})
        for k, frame in enumerate(markers):
            ns = k * 10_000_000
            w.write('/markers', cloud_from_points(frame, Header(stamp=stamp_from_ns(ns))), ns)
    return bag, model_file


@pytest.mark.parametrize('name', SIGNALS)
def test_signal_during_calibrate(name, static_trial, tmp_path):
    bag, model_file = static_trial
    out = tmp_path / 'calibrated.yaml'
    out.write_text('name: previous\n')
    proc = subprocess.Popen(
        [sys.executable, '-c', SLOW_FSYNC, 'calibrate', str(bag), '--model', str(model_file),
         '-o', str(out), '--force'], env=env(), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == 'fsync'   # writing: the temporary is open
    assert temporaries(tmp_path) != []
    proc.send_signal(getattr(signal, name))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == SIGNALS[name], err
    assert temporaries(tmp_path) == []
    assert out.read_text() == 'name: previous\n'


def test_sigkill_then_a_rerun_removes_the_stale_temporary(long_bag, tmp_path):
    out = tmp_path / 'out.mcap'
    out.write_bytes(b'the previous output')
    proc = start_process(long_bag, out)
    wait_for(lambda: temporaries(tmp_path), proc, 'a temporary output')
    proc.kill()
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    stale = temporaries(tmp_path)
    assert len(stale) == 1 and f'.{proc.pid}.' in stale[0]   # nothing could clean it up
    assert out.read_bytes() == b'the previous output'
    short = tmp_path / 'short.mcap'
    assert main(['fourbar', str(short), '--noise', 'none', '--duration', '0.2']) == 0
    assert main(['process', str(short), str(out), '--params', str(PARAMS), '--force']) == 0
    assert temporaries(tmp_path) == []
    assert BagReader(out).summary()['complete']
