"""
Tests of kc_bag replay's /clock, window, loops, remaps, ROS arguments and subscriber wait.

Over a real DDS graph with localhost discovery, each test in a ROS_DOMAIN_ID of its own:
70-99, 10 per test session (the launch tests use 40-69, the node tests 100-199,
test_live 200-229, the allow-list test 230-232). The receiving side is a `Listener`, a
node whose rclpy context is initialised with ``args=[]``: it never reads ``sys.argv``,
so what it sees is what the replay published. Every wait has a deadline.
"""

import itertools
import os
import sys
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from kc_ros.bag import main
from kc_ros.core.errors import ParamError
from kc_ros.io.bagio import BagReader, BagWriter
from kc_ros.ros import live
from kc_ros.ros.conversions import stamp_from_ns, stamp_to_ns
from kc_ros.ros.live_graph import rcl_args
from test_live import in_thread, joined, Proc

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

_DOMAINS = itertools.count(70 + (os.getpid() % 3) * 10)
T0 = 1_700_000_000 * 10**9   # first log time of the test bags (ns)
MS = 10**6
_NAMES = itertools.count()


def write_bag(path, topics, n, period_ns, offsets=None, own_clock=False):
    """
    A bag of empty PointCloud2 messages: ``n`` per topic, ``period_ns`` apart.

    Topic ``t`` starts at ``T0 + offsets[t]``; each message's stamp is its log time and
    its frame_id the topic it was written on. Returns the log times per topic.
    ``own_clock``: also a ``/clock`` message (Clock, 0 s) logged at ``T0``.

    """
    times = {}
    with BagWriter(path) as bag:
        if own_clock:
            bag.add_topic('/clock', Clock)
            bag.write('/clock', Clock(), T0)
        for topic in topics:
            bag.add_topic(topic, PointCloud2)
            start = T0 + (offsets or {}).get(topic, 0)
            times[topic] = [start + k * period_ns for k in range(n)]
        for ns, topic in sorted((ns, t) for t, ts in times.items() for ns in ts):
            bag.write(topic, PointCloud2(header=Header(stamp=stamp_from_ns(ns),
                                                       frame_id=topic)), ns)
    return times


class Listener:
    """
    A node of its own that keeps what arrives, spun in a thread.

    ``got[topic]``: (stamp ns, frame_id, the node's clock ns) per message;
    ``clock``: (clock ns, monotonic receive time) per /clock message if ``clock``.

    """

    def __init__(self, domain, topics, use_sim_time=False, clock=False):
        self.context = Context()
        rclpy.init(args=[], context=self.context, domain_id=domain)
        self.node = rclpy.create_node(
            f'listener_{next(_NAMES)}', context=self.context, start_parameter_services=False,
            parameter_overrides=[Parameter('use_sim_time', value=use_sim_time)])
        self.got, self.clock, self.subs = {t: [] for t in topics}, [], []
        for topic in topics:
            self.subs.append(self.node.create_subscription(
                PointCloud2, topic, self._keep(topic), 1000))
        if clock:
            self.subs.append(self.node.create_subscription(
                Clock, '/clock', self._tick,
                QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._run = True
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _keep(self, topic):
        def callback(msg):
            self.got[topic].append((stamp_to_ns(msg.header.stamp), msg.header.frame_id,
                                    self.node.get_clock().now().nanoseconds))
        return callback

    def _tick(self, msg):
        self.clock.append((stamp_to_ns(msg.clock), time.monotonic()))

    def _spin(self):
        while self._run:
            self.executor.spin_once(timeout_sec=0.02)

    def matched(self, timeout=20.0):
        """Wait until every subscription has a publisher."""
        deadline = time.monotonic() + timeout
        while not all(s.get_publisher_count() for s in self.subs):
            assert time.monotonic() < deadline, 'the listener never matched the replay'
            time.sleep(0.01)

    def settle(self, quiet=0.3, timeout=10.0):
        """Wait until nothing arrived for ``quiet`` seconds."""
        deadline = time.monotonic() + timeout
        last, since = None, time.monotonic()
        while time.monotonic() < deadline:
            total = sum(map(len, self.got.values())) + len(self.clock)
            if total != last:
                last, since = total, time.monotonic()
            elif time.monotonic() - since > quiet:
                return
            time.sleep(0.02)

    def close(self):
        self._run = False
        self._thread.join(timeout=5)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture
def listeners():
    made = []
    yield lambda *args, **kwargs: made.append(Listener(*args, **kwargs)) or made[-1]
    for listener in made:
        listener.close()


def test_clock_follows_the_log_times(tmp_path, listeners):
    """/clock: each message's log time before it, the replay position between, at the rate."""
    domain = next(_DOMAINS)
    # 20 Hz for 1.5 s, and a /clock of the bag's own (0 s) that --clock replaces
    times = write_bag(tmp_path / 'c.mcap', ['/a'], 31, 50 * MS, own_clock=True)['/a']
    listener = listeners(domain, ['/a'], use_sim_time=True, clock=True)
    result = live.replay(tmp_path / 'c.mcap', rate=2.0, clock=100.0, wait_for_subscribers=1,
                         wait_timeout=20, delay=0.5, domain_id=domain)
    listener.settle()
    assert result.counts == {'/a': 31} and result.clock_messages >= 31 + 40
    assert list(result.skipped) == ['/clock']
    clock = np.array([c for c, _ in listener.clock])
    wall = np.array([w for _, w in listener.clock])
    assert len(clock) >= 50, f'only {len(clock)} /clock messages arrived'
    assert np.all(np.diff(clock) >= 0), 'the clock went backwards'
    assert clock.min() >= T0 and clock.max() == times[-1]
    in_between = set(clock.tolist()) - set(times)
    assert len(in_between) >= 20, 'no /clock ticks between the messages'
    assert len(set(times) & set(clock.tolist())) >= 0.9 * len(times)
    slope = np.polyfit(wall - wall[0], (clock - clock[0]) / 1e9, 1)[0]
    assert slope == pytest.approx(2.0, rel=0.25), 'the clock does not run at the rate'
    # the use_sim_time node's clock is the replay's: at the end the last log time,
    # and at each message (nearly) the message's own log time
    assert listener.node.get_clock().now().nanoseconds == times[-1]
    lags = [abs(now - stamp) for stamp, _, now in listener.got['/a']]
    assert len(lags) >= 28 and np.median(lags) <= 50 * MS


def test_start_and_duration_replay_only_the_window(tmp_path, listeners):
    domain = next(_DOMAINS)
    path = tmp_path / 'w.mcap'
    # /early sets the bag's first log time; /a starts 0.1 s later, at 100 Hz
    times = write_bag(path, ['/early', '/a'], 201, 10 * MS, offsets={'/a': 100 * MS})
    lo, hi = T0 + 505 * MS, T0 + 1505 * MS
    want = [t for t in times['/a'] if lo <= t < hi]
    assert len(want) == 100
    listener = listeners(domain, ['/a'], clock=True)
    done = threading.Event()   # record takes /clock like any topic of the allow-list
    recorder = in_thread(live.record, tmp_path / 'rec.mcap', ['/clock'], domain_id=domain,
                         stop=lambda counts: done.is_set())
    result = live.replay(path, rate=4.0, topics=['/a'], start=0.505, duration=1.0,
                         clock=200.0, wait_for_subscribers=1, wait_timeout=20, delay=0.5,
                         domain_id=domain)
    listener.settle()
    done.set()
    recorded = joined(*recorder, timeout=20)
    assert result.counts == {'/a': 100} and result.loops == 1
    stamps = [s for s, _, _ in listener.got['/a']]
    assert len(stamps) >= 95 and set(stamps) <= set(want)
    clock = [c for c, _ in listener.clock]
    assert clock and min(clock) >= lo and max(clock) < hi
    assert max(clock) == want[-1]
    assert recorded.types == {'/clock': 'rosgraph_msgs/msg/Clock'}
    kept = [stamp_to_ns(m.clock) for _, m, _, _ in BagReader(tmp_path / 'rec.mcap').messages()]
    assert len(kept) >= 20 and lo <= min(kept) and max(kept) < hi
    with pytest.raises(ParamError, match='start: 9.0 s is after the end'):
        live.replay(path, start=9.0, domain_id=domain)


def test_loops_replay_twice(tmp_path, listeners):
    domain = next(_DOMAINS)
    times = write_bag(tmp_path / 'l.mcap', ['/a'], 11, 10 * MS)['/a']
    listener = listeners(domain, ['/a'])
    result = live.replay(tmp_path / 'l.mcap', rate=2.0, loops=2, wait_for_subscribers=1,
                         wait_timeout=20, delay=0.5, domain_id=domain)
    listener.settle()
    assert result.loops == 2 and result.counts == {'/a': 22} and not result.interrupted
    stamps = [s for s, _, _ in listener.got['/a']]
    assert len(stamps) >= 20 and set(stamps) == set(times)
    assert sum(b < a for a, b in zip(stamps, stamps[1:])) == 1, 'not two passes in order'
    assert max(stamps.count(t) for t in times) == 2


def test_remap_and_ros_args_reach_only_their_topics(tmp_path, listeners, capfd):
    """
    kc_bag's --remap renames what it publishes; only --ros-args ... reaches rcl.

    The remaps swap /a and /b: were the tool's command line read by rcl too, its old
    remap syntax would swap them back. /c is remapped by rcl through --ros-args.

    """
    domain = next(_DOMAINS)
    path = tmp_path / 'r.mcap'
    write_bag(path, ['/a', '/b', '/c', '/d'], 21, 10 * MS)
    listener = listeners(domain, ['/a', '/b', '/c2', '/d'])
    player = Proc(['-m', 'kc_ros.bag', 'replay', path, '--rate', '4', '--remap', '/a:=/b',
                   '/b:=/a', '--wait-for-subscribers', '--wait-timeout', '20', '--delay',
                   '0.5', '--ros-args', '-r', '/c:=/c2'], domain)
    try:
        code, out, err = player.finish(timeout=40)
    finally:
        player.kill()
    listener.settle()
    assert code == 0, err
    assert '/a published as /b' in out and '/b published as /a' in out
    assert 'deprecated' not in err, err
    sources = {topic: {frame for _, frame, _ in got} for topic, got in listener.got.items()}
    assert sources == {'/a': {'/b'}, '/b': {'/a'}, '/c2': {'/c'}, '/d': {'/d'}}
    assert all(len(got) >= 19 for got in listener.got.values())
    # a remap that names no replayed topic, and ROS arguments that rcl refuses
    capfd.readouterr()
    assert main(['replay', str(path), '--remap', '/x:=/y']) == 2
    assert '/x is not a topic of the replay' in capfd.readouterr().err
    assert main(['replay', str(path), '--ros-args', '--no-such-flag']) == 2
    assert 'rcl refused the ROS arguments' in capfd.readouterr().err
    # "--" would hand what follows to rcl as non-ROS arguments (old-style remaps included)
    assert main(['replay', str(path), '--ros-args', '-r', '/a:=/b', '--', '/d:=/e']) == 2
    assert '/d:=/e' in capfd.readouterr().err
    with pytest.raises(ParamError, match=r'put --ros-args \.\.\. last'):
        rcl_args(['-r', '/a:=/b', '--', '/d:=/e'])
    assert rcl_args([]) == [] and rcl_args(['-r', 'a:=b']) == ['--ros-args', '-r', 'a:=b']


def test_remap_rules():
    names = live.remap_names(['a:=/s1/a', '/clock:=sim/clock', '/a:=/ignored'],
                             ['/a', '/b', '/clock'])
    assert names == {'/a': '/s1/a', '/b': '/b', '/clock': '/sim/clock'}   # first rule wins
    for rules, message in ((['/a'], 'expected FROM:=TO'), (['/a:='], 'expected FROM:=TO'),
                           (['/a:=/b c'], 'Invalid topic name'),
                           (['/a:=/b'], '/a and /b would both be published as /b'),
                           (['/c:=/d'], '/c is not a topic of the replay')):
        with pytest.raises(ParamError, match=message):
            live.remap_names(rules, ['/a', '/b'])


def test_the_command_line_of_the_process_does_not_reach_rcl(tmp_path, listeners, monkeypatch):
    """In process, ``sys.argv`` (here with an old-style remap) is not given to rcl."""
    domain = next(_DOMAINS)
    path = tmp_path / 'p.mcap'
    write_bag(path, ['/a'], 11, 10 * MS)
    monkeypatch.setattr(sys, 'argv', ['kc_bag', 'replay', str(path), '/a:=/leak'])
    listener = listeners(domain, ['/a', '/leak'])
    result = live.replay(path, rate=4.0, wait_for_subscribers=1, wait_timeout=10, delay=0.3,
                         domain_id=domain)
    listener.settle()
    assert result.counts == {'/a': 11}
    assert len(listener.got['/a']) >= 10 and listener.got['/leak'] == []


def test_wait_for_two_subscribers(tmp_path, listeners):
    domain = next(_DOMAINS)
    path = tmp_path / 's.mcap'
    times = write_bag(path, ['/a', '/b'], 21, 10 * MS)
    first = listeners(domain, ['/a', '/b'])
    stop = threading.Event()
    player = in_thread(live.replay, path, rate=2.0, wait_for_subscribers=2, wait_timeout=30,
                       delay=0.5, domain_id=domain, stop=stop)
    try:
        first.matched()
        time.sleep(0.7)
        assert player[0].is_alive() and first.got == {'/a': [], '/b': []}, \
            'the replay started with one subscriber of the two asked for'
        second = listeners(domain, ['/a', '/b'])   # joins late: discovered in a few s
        result = joined(*player, timeout=30)
    finally:
        stop.set()
    first.settle()
    second.settle()
    assert result.counts == {'/a': 21, '/b': 21}
    for listener in (first, second):
        for topic in ('/a', '/b'):
            stamps = [s for s, _, _ in listener.got[topic]]
            assert stamps[:1] == times[topic][:1], 'a subscriber missed the first message'
            assert len(stamps) >= 19
    # three wanted, two there: a clear error when the wait times out, nothing published
    before = {topic: len(got) for topic, got in first.got.items()}
    start = time.monotonic()
    with pytest.raises(live.SubscriberWait, match=r'waited 0.5 s for 3 subscribers on each '
                       r'topic; /a has [0-2], /b has [0-2] \(nothing was published'):
        live.replay(path, wait_for_subscribers=3, wait_timeout=0.5, domain_id=domain)
    assert time.monotonic() - start < 10
    first.settle(quiet=0.2)
    assert {t: len(got) for t, got in first.got.items()} == before, 'published anyway'


def test_a_stop_during_the_wait_publishes_nothing(tmp_path, listeners):
    """Stopped (Ctrl-C sets the same event) while waiting without a limit: nothing goes out."""
    domain = next(_DOMAINS)
    path = tmp_path / 'i.mcap'
    write_bag(path, ['/a'], 5, 10 * MS)
    listener = listeners(domain, ['/a'])
    stop = threading.Event()
    player = in_thread(live.replay, path, wait_for_subscribers=3, wait_timeout=None,
                       domain_id=domain, stop=stop)
    listener.matched()
    time.sleep(0.3)
    assert player[0].is_alive(), 'the replay did not wait for three subscribers'
    stop.set()
    result = joined(*player, timeout=10)
    assert result.interrupted and result.counts == {'/a': 0}
    listener.settle(quiet=0.2)
    assert listener.got['/a'] == []
