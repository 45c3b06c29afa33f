"""
Tests of kc_bag replay and record (kc_ros.ros.live) over a real DDS graph.

Each test has its own ROS_DOMAIN_ID (200-229; the node tests use 100-199,
test_replay_clock 70-99) and localhost discovery. The command-line tests run
``python -m kc_ros.bag`` as subprocesses, as a user would; the others run `replay`
and `record` in threads, each with its own rclpy context. Every wait has a deadline.
"""

import itertools
import os
from pathlib import Path
import queue
import signal
import subprocess
import sys
import threading
import time

from mcap.reader import make_reader
import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2
import yaml

from kc_ros.bag import main
from kc_ros.io.bagio import BagReader, BagWriter
from kc_ros.ros import live
from kc_ros.ros.conversions import estimate_arrays_from_trajectory, stamp_from_ns, stamp_to_ns

# lark (under rosidl type support) imports the deprecated sre_parse/sre_constants
pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / 'config' / 'kc_node.yaml'
NODE = ROOT / 'kc_ros' / 'ros' / 'node.py'
_DOMAINS = itertools.count(200 + (os.getpid() % 3) * 10)   # 10 ids per test session


def env_for(domain):
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get('PYTHONPATH')) if p)
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONPATH=path,
                ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')


class Proc:
    """A subprocess whose stderr lines are collected by a thread (waits with deadlines)."""

    def __init__(self, argv, domain):
        self.popen = subprocess.Popen([sys.executable, *map(str, argv)], env=env_for(domain),
                                      cwd=ROOT, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True)
        self.lines, self.err = queue.Queue(), []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self):
        for line in self.popen.stderr:
            self.err.append(line)
            self.lines.put(line)

    def wait_for_line(self, text, timeout):
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f'no line {text!r} within {timeout} s; stderr: '
                                     f'{"".join(self.err)}')
            try:
                if text in self.lines.get(timeout=left):
                    return
            except queue.Empty:
                pass

    def finish(self, timeout, sig=None):
        """Optionally send ``sig``; wait for exit; return (status, stdout, stderr)."""
        if sig is not None:
            self.popen.send_signal(sig)
        try:
            out, _ = self.popen.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            out, _ = self.popen.communicate()
            raise AssertionError(f'{self.popen.args} did not end within {timeout} s; '
                                 f'stderr: {"".join(self.err)}') from None
        self._thread.join(timeout=5)
        return self.popen.returncode, out, ''.join(self.err)

    def kill(self):
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.communicate()


@pytest.fixture
def procs():
    started = []
    yield lambda argv, domain: started.append(Proc(argv, domain)) or started[-1]
    for proc in started:
        proc.kill()


@pytest.fixture(scope='module')
def fourbar_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('live') / 'fourbar.mcap'
    assert main(['fourbar', str(path), '--noise', 'gaussian', '--seed', '4']) == 0
    return path


def raw_messages(path):
    out = {}
    with open(path, 'rb') as f:
        for _, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append(bytes(message.data))
    return out


def same_payload(got, sent):
    """The bytes sent, but for the padding to 4 bytes the middleware may add in transport."""
    return got == sent or (got[:len(sent)] == sent and len(got) == len(sent) + (-len(sent) % 4)
                           and not any(got[len(sent):]))


def in_thread(function, *args, **kwargs):
    """Run ``function`` in a thread; return (thread, result box)."""
    box = {}

    def target():
        try:
            box['result'] = function(*args, **kwargs)
        except BaseException as exc:   # reported by the test
            box['error'] = exc
    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, box


def joined(thread, box, timeout):
    thread.join(timeout)
    assert not thread.is_alive(), f'thread did not end within {timeout} s'
    if 'error' in box:
        raise box['error']
    return box['result']


# ---------------------------------------------------------------- command line

def test_replay_into_record_reproduces_the_bag(tmp_path, procs, fourbar_bag):
    domain = next(_DOMAINS)
    recorded = tmp_path / 'rec.mcap'
    topics = ['/markers', '/truth/coordinates', 'truth/markers']   # a relative name too
    recorder = procs(['-m', 'kc_ros.bag', 'record', recorded, '--topics', *topics], domain)
    player = procs(['-m', 'kc_ros.bag', 'replay', fourbar_bag, '--rate', '2', '--topics',
                    '/markers', '/truth/coordinates', '/truth/markers',
                    '--wait-for-subscribers', '--wait-timeout', '20', '--delay', '0.5'],
                   domain)
    recorder.wait_for_line('kc_bag record: recording', timeout=20)
    code, out, err = player.finish(timeout=30)
    assert code == 0, err
    assert 'published 603 messages on 3 topics' in out
    code, out, err = recorder.finish(timeout=15, sig=signal.SIGINT)
    assert code == 0, err
    assert 'Traceback' not in err and '/markers (sensor_msgs/msg/PointCloud2): 201' in out
    got, want = raw_messages(recorded), raw_messages(fourbar_bag)
    assert sorted(got) == ['/markers', '/truth/coordinates', '/truth/markers']
    for topic, messages in got.items():
        assert len(messages) == len(want[topic]), topic
        assert all(map(same_payload, messages, want[topic])), topic
    info = BagReader(recorded).summary()
    assert info['complete'] and info['profile'] == 'ros2'
    with open(recorded, 'rb') as f:   # rosbag2's metadata record, as the writer's other bags
        records = [(m.name, m.metadata) for m in make_reader(f).iter_metadata()]
    assert [name for name, _ in records] == ['rosbag2']
    meta = yaml.safe_load(records[0][1]['serialized_metadata'])
    assert meta['ros_distro'] == (os.environ.get('ROS_DISTRO') or 'jazzy')
    assert {t['topic_metadata']['name']: t['message_count']
            for t in meta['topics_with_message_count']} == {t: 201 for t in got}
    # process and score accept the recording, and score it as the original
    for bag in (recorded, fourbar_bag):
        assert main(['process', str(bag), str(tmp_path / f'{bag.stem}_out.mcap'),
                     '--params', str(PARAMS)]) == 0
    from kc_ros.bag.score import score
    a, b = score(tmp_path / 'rec_out.mcap'), score(tmp_path / 'fourbar_out.mcap')
    np.testing.assert_array_equal(a.eta, b.eta)
    assert a.frames_scored == b.frames_scored == 199


def test_record_refuses_an_existing_file_and_stops_after_duration(tmp_path, capsys):
    out = tmp_path / 'r.mcap'
    out.write_bytes(b'keep')
    assert main(['record', str(out), '--topics', '/x']) == 2
    assert 'file exists' in capsys.readouterr().err and out.read_bytes() == b'keep'
    start = time.monotonic()
    result = live.record(tmp_path / 'empty.mcap', ['/nobody'], duration=0.5,
                         domain_id=next(_DOMAINS))
    assert 0.5 <= time.monotonic() - start < 10
    assert result.never_seen == ['/nobody'] and result.counts == {}
    assert BagReader(tmp_path / 'empty.mcap').summary()['complete']


def test_replay_stops_cleanly_on_ctrl_c(tmp_path, procs, fourbar_bag):
    domain = next(_DOMAINS)
    player = procs(['-m', 'kc_ros.bag', 'replay', fourbar_bag, '--loop', '--topics',
                    '/markers'], domain)
    deadline = time.monotonic() + 20
    result = live.record(tmp_path / 'some.mcap', ['/markers'], domain_id=domain,
                         stop=lambda c: c.get('/markers', 0) >= 5 or time.monotonic() > deadline)
    assert result.counts.get('/markers', 0) >= 5, 'the replay never published'
    code, out, err = player.finish(timeout=15, sig=signal.SIGINT)
    assert code == 130 and 'interrupted after' in out and 'Traceback' not in err


# ---------------------------------------------------------------- in process

def test_replay_loops_until_stopped(tmp_path):
    domain = next(_DOMAINS)
    short = tmp_path / 'short.mcap'
    assert main(['fourbar', str(short), '--noise', 'none', '--duration', '0.2']) == 0
    source = raw_messages(short)['/markers']
    assert len(source) == 21
    deadline = time.monotonic() + 30
    ready, stop_replay = threading.Event(), threading.Event()
    recorder = in_thread(live.record, tmp_path / 'loop.mcap', ['/markers'], domain_id=domain,
                         on_ready=lambda topics: ready.set(),
                         stop=lambda counts: counts.get('/markers', 0) >= 50
                         or time.monotonic() > deadline)
    player = in_thread(live.replay, short, rate=4.0, loop=True, topics=['/markers'],
                       wait_for_subscribers=1, wait_timeout=20, delay=0.3, domain_id=domain,
                       stop=stop_replay)
    assert ready.wait(20), 'the recorder never matched the replay'
    result = joined(*recorder, timeout=40)
    stop_replay.set()
    replayed = joined(*player, timeout=20)
    assert replayed.interrupted and replayed.loops >= 2
    got = raw_messages(tmp_path / 'loop.mcap')['/markers']
    assert result.counts['/markers'] == len(got) >= 50
    assert all(same_payload(m, source[i % 21]) for i, m in enumerate(got))


class QuietAfter:
    """
    Stop condition for `record`: enough messages, or quiet after ``done``, or a timeout.

    True once every topic has ``n`` messages, or ``done`` is set and nothing came
    for ``quiet`` seconds, or ``timeout`` seconds passed.

    """

    def __init__(self, done, topics, n, timeout, quiet=1.0):
        self.done, self.topics, self.n, self.quiet = done, topics, n, quiet
        self.deadline = time.monotonic() + timeout
        self.last, self.since = None, time.monotonic()

    def __call__(self, counts):
        now = time.monotonic()
        total = sum(counts.values())
        if total != self.last:
            self.last, self.since = total, now
        return (all(counts.get(t, 0) >= self.n for t in self.topics) or now > self.deadline
                or (self.done.is_set() and now - self.since > self.quiet))


def warmed_stream(path, fourbar_bag):
    """
    The four-bar /markers 2 s later, after two warm-up frames at 0 s and 1 s.

    The node's first frame takes a few hundred ms (JIT-compiled kernels load) and
    frames arriving meanwhile are lost; the warm-up frames take that cost, and the
    1 s gap after them restarts the smoother, for the node and for process alike.

    """
    reader = BagReader(fourbar_bag)
    frames = [(stamp_to_ns(m.header.stamp), m) for _, m, _, _ in reader.messages('/markers')]
    with BagWriter(path) as bag:
        bag.add_topic('/markers', PointCloud2)
        first = frames[0][1]
        for ns, msg in [(0, first), (10**9, first)] + [(ns + 2 * 10**9, m) for ns, m in frames]:
            msg.header.stamp = stamp_from_ns(ns)
            bag.write('/markers', msg, ns)
    return path


def test_node_outputs_equal_process(tmp_path, procs, fourbar_bag):
    """A running kc_node fed by replay publishes what kc_bag process computes (1e-12)."""
    if not NODE.is_file() or not PARAMS.is_file():
        pytest.skip(f'kc_ros/ros/node.py or config/kc_node.yaml not there yet ({NODE}, {PARAMS})')
    domain = next(_DOMAINS)
    stream = warmed_stream(tmp_path / 'stream.mcap', fourbar_bag)
    node = procs(['-m', 'kc_ros.ros.node', '--ros-args', '--params-file', PARAMS], domain)
    ready, replay_done = threading.Event(), threading.Event()
    wanted = ('/consistent/coordinates', '/joint_states')
    recorder = in_thread(live.record, tmp_path / 'node.mcap', list(wanted), domain_id=domain,
                         on_ready=lambda topics: ready.set(),
                         stop=QuietAfter(replay_done, wanted, 203, timeout=40))
    if not ready.wait(25):
        code = node.popen.poll()
        raise AssertionError(f'kc_node outputs never appeared (node exit status {code}); '
                             f'stderr: {"".join(node.err)}')
    replayed = live.replay(stream, topics=['/markers'], wait_for_subscribers=1,
                           wait_timeout=20, delay=0.5, domain_id=domain)
    replay_done.set()
    assert replayed.counts == {'/markers': 203}
    joined(*recorder, timeout=45)
    code, _, err = node.finish(timeout=15, sig=signal.SIGINT)
    assert code == 0, err

    from_node = {}
    for _, msg, _, _ in BagReader(tmp_path / 'node.mcap').messages('/consistent/coordinates'):
        from_node[stamp_to_ns(msg.header.stamp)] = estimate_arrays_from_trajectory(msg)
    # The node's input is best effort: a frame lost in transport (rare on localhost) is not
    # an error of either side, so process is given exactly the frames the node got.
    assert len(from_node) >= 190, f'the node published only {len(from_node)} of 203 frames'
    source = tmp_path / 'as_received.mcap'
    reader = BagReader(stream)
    with BagWriter(source) as bag:
        bag.add_channel('/markers', reader.channel_info('/markers'))
        for _, data, log_ns, pub_ns in reader.messages('/markers', decode=False):
            if log_ns in from_node:   # log time = stamp in this bag
                bag.write_serialized('/markers', data, log_ns, pub_ns)
    offline_out = tmp_path / 'processed.mcap'
    assert main(['process', str(source), str(offline_out), '--params', str(PARAMS)]) == 0
    from_process = {}
    for _, msg, _, _ in BagReader(offline_out).messages('/consistent/coordinates'):
        from_process[stamp_to_ns(msg.header.stamp)] = estimate_arrays_from_trajectory(msg)
    assert sorted(from_process) == sorted(from_node)
    for ns, (names, *arrays) in from_node.items():
        want_names, *want = from_process[ns]
        assert names == want_names
        for got, ref in zip(arrays, want):
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
