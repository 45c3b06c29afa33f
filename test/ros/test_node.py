"""
Tests of kc_ros.ros.node over a real DDS graph: the node runs as a subprocess, as users start it.

Every node process gets its own ROS_DOMAIN_ID (localhost discovery); the test side is an
rclpy ``Context`` in the same domain with one node and an executor. Every wait spins that
executor until a condition holds or a deadline passes. Most tests share one node process
(module fixture `shared`); a stream that must match the offline pipeline first resets the
node's stream state with a ``set_parameters`` call (any accepted call rebuilds the pipeline).
"""

import fcntl
from functools import partial
import itertools
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState, PointCloud2, PointField
from std_msgs.msg import Header
from trajectory_msgs.msg import JointTrajectory
import yaml

from kc_ros import load_model, load_params, Pipeline
from kc_ros.core.errors import FrameError
from kc_ros.core.params import SPEC
from kc_ros.ros.conversions import (cloud_from_points, estimate_arrays_from_trajectory,
                                    markers_from_cloud, stamp_from_ns, stamp_to_ns, stamp_to_sec)
from ros2_tools import call_answered

# lark (under rosidl type support) imports the deprecated sre_parse/sre_constants
pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

ROOT = Path(__file__).resolve().parents[2]
PARAMS_FILE = ROOT / 'config' / 'kc_node.yaml'
FRAME_ID = 'mocap'
DT_NS = 10_000_000                       # 100 Hz
OUTPUTS = {'consistent/markers': PointCloud2, 'consistent/velocities': PointCloud2,
           'consistent/accelerations': PointCloud2, 'consistent/coordinates': JointTrajectory,
           'joint_states': JointState}
CLOUD_FIELDS = {'consistent/markers': 'points', 'consistent/velocities': 'point_velocities',
                'consistent/accelerations': 'point_accelerations'}
_STAMPS = itertools.count(1_700_000_000 * 10**9, 10**9)   # stream start times, 1 s apart


def _domain_block(size=25):
    """
    Reserve a block of ROS_DOMAIN_IDs in 100-199 for this session (ids in turn within it).

    An exclusive lock file per block, held until the process exits, keeps two sessions on
    this machine (another pytest run, another xdist worker) out of each other's domains;
    the ids cycle within the block, so that a session with many node processes does not
    run into the next block.

    """
    folder = Path(tempfile.gettempdir()) / 'kc_ros_test_domains'
    folder.mkdir(exist_ok=True)
    for block in range(100 // size):
        lock = open(folder / f'{size}_{block}.lock', 'w')
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.close()
            continue
        _LOCKS.append(lock)
        return itertools.cycle(range(100 + block * size, 100 + (block + 1) * size))
    block = os.getpid() % (100 // size)
    return itertools.cycle(range(100 + block * size, 100 + (block + 1) * size))


_LOCKS = []
_DOMAINS = _domain_block()   # one id per node process


def new_domain():
    return next(_DOMAINS)


def stream_start(n_frames):
    """Start stamp (ns) of a new stream of n_frames at 100 Hz, after every earlier stream."""
    start = next(_STAMPS)
    for _ in range(n_frames // 100):
        next(_STAMPS)
    return start


@pytest.fixture(scope='session', autouse=True)
def warm_numba_cache():
    """Compile (or load) the numba kernels once here, so node processes start in ~1 s."""
    params = load_params(PARAMS_FILE)
    pipe = Pipeline(load_model(params.model_path()), params)
    for k in range(3):
        pipe.step(0.01 * k, np.array([[2.0, 0.02 * k, 0.0], [7.0, 4.0, 0.0]]))


def clouds(markers, start_ns, dtype=np.float64, step_ns=DT_NS):
    """One PointCloud2 per frame of markers (n_frames, n_markers, 3), stamps from start_ns."""
    return [cloud_from_points(m, Header(stamp=stamp_from_ns(start_ns + k * step_ns),
                                        frame_id=FRAME_ID), dtype)
            for k, m in enumerate(markers)]


def offline(frames, overrides=None, model_path=None):
    """What `Pipeline.step` gives for the same clouds: stamp (ns) -> Estimate."""
    params = load_params(PARAMS_FILE, overrides)
    model = load_model(model_path or params.model_path())
    pipe, out = Pipeline(model, params), {}
    for cloud in frames:
        try:
            out[stamp_to_ns(cloud.header.stamp)] = pipe.step(
                stamp_to_sec(cloud.header.stamp), markers_from_cloud(cloud, model.n_markers))
        except FrameError:
            pass
    return out


class NodeProcess:
    """``python -m kc_ros.ros.node --ros-args --params-file config/kc_node.yaml`` in a domain."""

    def __init__(self, folder, domain, *ros_args, params_file=PARAMS_FILE):
        path = os.pathsep.join(p for p in (str(ROOT), os.environ.get('PYTHONPATH')) if p)
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONPATH=path,
                   ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
        self.log = Path(folder) / f'kc_node_{domain}.stderr'
        with open(self.log, 'w') as err:
            # the working folder is not the project: the model resolves via the package config
            self.proc = subprocess.Popen(
                [sys.executable, '-m', 'kc_ros.ros.node', '--ros-args', '--params-file',
                 str(params_file), *ros_args], cwd=folder, env=env, stdout=subprocess.DEVNULL,
                stderr=err)

    def stderr(self):
        return self.log.read_text()

    def started(self, timeout=60.0):
        """
        Wait for this process's node to say its model (rclpy set up, its handlers in place):
        an endpoint seen in the domain may be a node of an earlier process that DDS still
        lists for a while.
        """
        deadline = time.monotonic() + timeout
        while ']: model ' not in self.stderr():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f'the node did not start: {self.stderr()[-2000:]}')
            time.sleep(0.02)

    def wait(self, timeout=30.0):
        return self.proc.wait(timeout=timeout)

    def stop(self, sig=signal.SIGINT, timeout=30.0):
        """Send `sig`; return (exit code, stderr)."""
        self.proc.send_signal(sig)
        return self.wait(timeout), self.stderr()

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=30.0)


class Graph:
    """The test side: a Context in the node's domain, a publisher and the output subscribers."""

    def __init__(self, domain, ns='', markers_topic=None, proc=None):
        self.proc = proc
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('kc_node_test', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        # reliable, volatile, keep-last: the node's subscription must accept a reliable writer
        self.pub = self.node.create_publisher(PointCloud2, markers_topic or f'{ns}/markers',
                                              QoSProfile(depth=100))
        self.n_published = 0
        self.outputs = {name: {} for name in OUTPUTS}   # name -> {stamp ns: [messages]}
        self.subs = [self.node.create_subscription(kind, f'{ns}/{name}',
                                                   partial(self._store, name),
                                                   QoSProfile(depth=1000))
                     for name, kind in OUTPUTS.items()]
        self.status_name = f'{ns}/kc_node: kinematic consistency'
        self.diagnostics = []
        self.subs.append(self.node.create_subscription(
            DiagnosticArray, '/diagnostics', self._on_diagnostics, QoSProfile(depth=100)))
        self.set_client = self.node.create_client(SetParameters, f'{ns}/kc_node/set_parameters')
        self.get_client = self.node.create_client(GetParameters, f'{ns}/kc_node/get_parameters')
        self.describe_client = self.node.create_client(DescribeParameters,
                                                       f'{ns}/kc_node/describe_parameters')

    @property
    def coordinates(self):
        return self.outputs['consistent/coordinates']

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)

    def _store(self, name, msg):
        self.outputs[name].setdefault(stamp_to_ns(msg.header.stamp), []).append(msg)

    def _on_diagnostics(self, msg):
        for status in msg.status:
            if status.name == self.status_name:
                values = {kv.key: _number(kv.value) for kv in status.values}
                values.update(level=status.level, message=status.message,
                              hardware_id=status.hardware_id,
                              stamp_ns=stamp_to_ns(msg.header.stamp))
                self.diagnostics.append(values)

    # -- waiting --------------------------------------------------------------------------
    def spin_until(self, condition, timeout, what, fail=True):
        """Spin until condition() is true; False (or AssertionError if `fail`) at the deadline."""
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                if not fail:
                    return False
                raise AssertionError(f'timed out after {timeout} s waiting for {what}'
                                     f'{self._stderr_tail()}')
            self.executor.spin_once(timeout_sec=0.02)
        return True

    def _stderr_tail(self):
        return '' if self.proc is None else f'; node stderr:\n{self.proc.stderr()[-3000:]}'

    def connect(self, timeout=30.0):
        """Wait until the node's endpoints and services match ours."""
        self.spin_until(lambda: self.pub.get_subscription_count() >= 1
                        and all(s.get_publisher_count() >= 1 for s in self.subs)
                        and all(c.service_is_ready() for c in (
                            self.set_client, self.get_client, self.describe_client)),
                        timeout, 'the node to match')

    def diagnostics_after(self, t_ns=None, condition=None, timeout=10.0):
        """First diagnostics generated after t_ns (default now) that satisfies condition."""
        t_ns = time.time_ns() if t_ns is None else t_ns

        def found():
            return next((d for d in self.diagnostics if d['stamp_ns'] > t_ns
                         and (condition is None or condition(d))), None)
        self.spin_until(lambda: found() is not None, timeout, 'diagnostics')
        return found()

    # -- frames and parameters ------------------------------------------------------------
    def publish(self, cloud):
        self.pub.publish(cloud)
        self.n_published += 1

    def send(self, cloud, timeout=30.0):
        """Publish a good frame until its consistent/coordinates arrives; return that."""
        key = stamp_to_ns(cloud.header.stamp)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.publish(cloud)   # again only if a best-effort sample was lost
            if self.spin_until(lambda: key in self.coordinates, 5.0, 'output', fail=False):
                return self.coordinates[key][0]
        raise AssertionError(f'no consistent/coordinates for stamp {key} within {timeout} s')

    def send_bad(self, cloud, reason, timeout=30.0):
        """Publish a bad frame until diagnostics count one more drop for `reason`; return those."""
        key = f'dropped.{reason}'
        before = self.diagnostics_after()[key]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            start = time.time_ns()
            self.publish(cloud)

            def counted():
                return next((d for d in self.diagnostics
                             if d['stamp_ns'] > start and d[key] > before), None)
            if self.spin_until(lambda: counted() is not None, 5.0, key, fail=False):
                return counted()
        raise AssertionError(f'{key} did not increase within {timeout} s')

    def call(self, client, request, timeout=10.0, attempts=3):
        """`ros2_tools.call_answered`, the node's stderr with the failure."""
        try:
            return call_answered(client, request, lambda done, t: self.spin_until(
                done, t, client.srv_name, fail=False), timeout, attempts)
        except AssertionError as e:
            raise AssertionError(f'{e}{self._stderr_tail()}') from None

    def set_params(self, values):
        """SetParameters on the node; return the list of SetParametersResult."""
        request = SetParameters.Request(
            parameters=[Parameter(n, value=v).to_parameter_msg() for n, v in values.items()])
        return self.call(self.set_client, request).results

    def get_param(self, name):
        value = self.call(self.get_client, GetParameters.Request(names=[name])).values[0]
        return parameter_value_to_python(value)

    def reset_stream(self):
        """Any accepted set_parameters rebuilds the node's pipeline: a fresh stream."""
        result, = self.set_params({'method': 'kcp'})
        assert result.successful, result.reason


def _number(text):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def send_and_compare(graph, msgs, expected):
    """
    Send msgs in order: those with an `expected` estimate (stamp ns -> Estimate) until their
    output is out (the node's reader is best effort), the others once; then wait for every
    output of the expected ones, check that the node published those and no other, and
    compare their generalized coordinates to the estimates (1e-9). Returns the sorted keys.
    """
    for msg in msgs:
        if stamp_to_ns(msg.header.stamp) in expected:
            graph.send(msg)
        else:
            graph.publish(msg)
    keys = sorted(expected)
    graph.spin_until(lambda: all(k in graph.outputs[n] for n in OUTPUTS for k in keys),
                     20.0, 'every output of every frame')
    assert sorted(graph.coordinates) == keys
    for key in keys:
        _, q, qd, qdd = estimate_arrays_from_trajectory(graph.coordinates[key][0])
        est = expected[key]
        for got, want in ((q, est.q), (qd, est.qd), (qdd, est.qdd)):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    return keys


def check_stream(graph, frames, expected, model_path=None):
    """Every output of every frame: stamp, frame_id, and values equal to `expected`."""
    keys = [stamp_to_ns(c.header.stamp) for c in frames]
    graph.spin_until(lambda: all(k in graph.outputs[n] for n in OUTPUTS for k in keys), 60.0,
                     'every output of every frame')
    model = load_model(model_path or load_params(PARAMS_FILE).model_path())
    assert sorted(expected) == keys
    for key in keys:
        est = expected[key]
        msgs = {name: graph.outputs[name][key] for name in OUTPUTS}
        for name, got in msgs.items():
            assert len(got) == 1, f'{name}: {len(got)} messages for stamp {key}'
            assert got[0].header.frame_id == FRAME_ID
            assert stamp_to_ns(got[0].header.stamp) == key
        names, q, qd, qdd = estimate_arrays_from_trajectory(msgs['consistent/coordinates'][0])
        assert names == model.coordinate_names
        for got, want in ((q, est.q), (qd, est.qd), (qdd, est.qdd)):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        for name, field in CLOUD_FIELDS.items():
            cloud = msgs[name][0]
            types = [f.datatype for f in cloud.fields]
            if name == 'consistent/markers':     # x, y, z and the per-point status
                assert types == [PointField.FLOAT64] * 3 + [PointField.UINT8]
                raw = np.frombuffer(bytes(cloud.data), np.uint8).reshape(-1, 32)
                np.testing.assert_array_equal(raw[:, 24], est.point_status)
                points = raw[:, :24].copy().view('<f8')
            else:
                assert types == [PointField.FLOAT64] * 3
                points = np.frombuffer(bytes(cloud.data), '<f8').reshape(-1, 3)
            np.testing.assert_allclose(points, getattr(est, field), rtol=0, atol=1e-12)
        joints = msgs['joint_states'][0]
        assert tuple(joints.name) == model.angle_names
        np.testing.assert_allclose(joints.position, est.q[list(model.angle_index)], rtol=0,
                                   atol=1e-12)
        np.testing.assert_allclose(joints.velocity, est.qd[list(model.angle_index)], rtol=0,
                                   atol=1e-12)


@pytest.fixture(scope='module')
def shared(tmp_path_factory, trial):
    """
    One node process (diagnostics every 0.2 s) and a connected test graph.

    Its writers keep 1000 messages (``qos_depth``): the 100 frames that 'auto' holds come
    out at once, and with the default 100 a test process slowed by the other tests could
    miss the first of them (a keep-last writer drops what its reader has not taken yet).
    """
    domain = new_domain()
    proc = NodeProcess(tmp_path_factory.mktemp('shared'), domain, '-p',
                       'diagnostics_period:=0.2', '-p', 'qos_depth:=1000')
    graph = Graph(domain, proc=proc)
    try:
        graph.connect()
        # Until every output and diagnostics arrived once, the node's writers may not have
        # matched our readers yet; these frames are not checked.
        start = stream_start(100)
        for cloud in clouds(trial[:100], start):
            graph.send(cloud)
            if all(graph.outputs[n] for n in OUTPUTS) and graph.diagnostics:
                break
        graph.spin_until(lambda: all(graph.outputs[n] for n in OUTPUTS) and graph.diagnostics,
                         20.0, 'a first message on every output')
        yield graph
    finally:
        graph.close()
        proc.kill()


# -- the stream ---------------------------------------------------------------------------
def stream_and_diagnose(shared, frames):
    """Send a fresh stream, check every output; /diagnostics before and after it."""
    shared.reset_stream()
    before = shared.diagnostics_after()
    for cloud in frames:
        shared.send(cloud)
    check_stream(shared, frames, offline(frames))
    after = shared.diagnostics_after(condition=lambda d: d['frames_published']
                                     >= before['frames_published'] + len(frames))
    return before, after


@pytest.mark.parametrize('dtype', [np.float64, np.float32])
def test_stream_matches_offline_pipeline(shared, trial, dtype):
    frames = clouds(trial, stream_start(len(trial)), dtype)
    before, after = stream_and_diagnose(shared, frames)
    assert after['frames_published'] - before['frames_published'] == len(frames)
    assert after['frames_received'] - before['frames_received'] == len(frames)
    assert after['frames_dropped'] == before['frames_dropped']
    assert after['smoother_restarts'] - before['smoother_restarts'] == 1
    during = [d for d in shared.diagnostics
              if before['stamp_ns'] < d['stamp_ns'] <= after['stamp_ns']]
    # OK in each period with frames; STALE in one without (the stream may have ended)
    assert any(d['period.frames'] for d in during)
    assert all(d['level'] == (b'\x00' if d['period.frames'] else b'\x03') for d in during)
    last = offline(frames)[stamp_to_ns(frames[-1].header.stamp)]
    for key, value in (('position', last.residual), ('velocity', last.velocity_residual),
                       ('acceleration', last.acceleration_residual)):
        np.testing.assert_equal(after[f'residual.{key}.last'], float(f'{value:.3e}'))
    assert after['iterations.last'] == last.iterations
    assert after['compute_ms.max'] >= after['compute_ms.mean'] > 0
    assert after['points.reconstructed'] == after['points.unrecoverable'] == 0
    assert after['model'] == 'fourbar' and after['method'] == 'kcp'
    assert after['hardware_id'] == '/markers'


def test_gap_restarts_smoother(shared, trial):
    start = stream_start(200)
    # a 0.5 s gap: beyond smoother.max_gap (0.2 s), within input.max_stamp_jump (1 s)
    frames = clouds(trial[:30], start) + clouds(trial[30:60], start + 80 * DT_NS)
    before, after = stream_and_diagnose(shared, frames)
    # the first frame of the stream and the frame after the gap
    assert after['smoother_restarts'] - before['smoother_restarts'] == 2
    assert after['frames_dropped'] == before['frames_dropped']


def test_burst_faster_than_processing(shared, trial):
    """The full queue discards frames: counted from sequence numbers; the rest is published."""
    n = 1000
    start = stream_start(n + 1)
    frames = clouds(np.resize(trial, (n + 1,) + trial.shape[1:]), start)
    burst, last = frames[:n], frames[n]
    shared.reset_stream()
    before, sent = shared.diagnostics_after(), shared.n_published
    for cloud in burst:
        shared.publish(cloud)
    shared.send(last)   # in order after the burst: every burst output came before it
    sent = shared.n_published - sent
    got = [k for k in (stamp_to_ns(c.header.stamp) for c in burst) if k in shared.coordinates]
    after = shared.diagnostics_after(condition=lambda d: d['frames_received']
                                     + d['frames_missed'] - before['frames_received']
                                     - before['frames_missed'] >= sent)
    received = after['frames_received'] - before['frames_received']
    # Dropped: `last` again (send) when its output was slow to come here, each copy the node
    # takes after the first as stamp_order; and, when the queue discarded more than
    # input.max_stamp_jump (1 s) of frames in a row (a slow machine), the frames after
    # the gap as stamp_jump. Nothing else.
    again = after['frames_dropped'] - before['frames_dropped']
    order, jump = (after.get(f'dropped.{k}', 0) - before.get(f'dropped.{k}', 0)
                   for k in ('stamp_order', 'stamp_jump'))
    assert again == order + jump and order <= sent - n - 1
    # every other frame taken is published; the outputs the node publishes faster than this
    # process takes them may be overwritten in the writers' keep-last history (DDS's part)
    assert after['frames_published'] - before['frames_published'] == received - again
    assert 0 < len(got) + 1 <= received - again <= n + 1
    assert after['frames_missed'] - before['frames_missed'] == sent - received
    assert got == sorted(got)


# -- bad input ----------------------------------------------------------------------------
def _cloud_xy(points, header):
    cloud = cloud_from_points(points, header, np.float32)
    cloud.fields = cloud.fields[:2]
    return cloud


def _cloud_int(points, header):
    cloud = cloud_from_points(points, header, np.float32)
    for f in cloud.fields:
        f.datatype = PointField.INT32
    return cloud


BAD = {  # case: (reason, cloud from (markers, header, previous stamp ns))
    'three_points': ('point_count',
                     lambda m, h, prev: cloud_from_points(np.vstack([m, m[:1]]), h)),
    'one_point': ('point_count', lambda m, h, prev: cloud_from_points(m[:1], h)),
    'no_z_field': ('fields', lambda m, h, prev: _cloud_xy(m, h)),
    'int32_fields': ('datatype', lambda m, h, prev: _cloud_int(m, h)),
    'all_nan': ('all_missing', lambda m, h, prev: cloud_from_points(np.full_like(m, np.nan), h)),
    'all_inf': ('all_missing', lambda m, h, prev: cloud_from_points(np.full_like(m, np.inf), h)),
    'stamp_equal': ('stamp_order', lambda m, h, prev: cloud_from_points(
        m, Header(stamp=stamp_from_ns(prev), frame_id=FRAME_ID))),
    'stamp_before': ('stamp_order', lambda m, h, prev: cloud_from_points(
        m, Header(stamp=stamp_from_ns(prev - DT_NS // 2), frame_id=FRAME_ID))),
}


@pytest.mark.parametrize('case', list(BAD))
def test_bad_frame_is_dropped_and_counted(shared, trial, case):
    reason, make = BAD[case]
    first, bad, good = clouds(trial[40:43], stream_start(3))
    shared.send(first)
    markers = markers_from_cloud(bad, 2)
    bad = make(markers, bad.header, stamp_to_ns(first.header.stamp))
    diagnostics = shared.send_bad(bad, reason)
    assert diagnostics['level'] == b'\x01'   # WARN
    assert 'dropped' in diagnostics['message']
    coords = shared.send(good)            # the next good frame is processed normally
    assert coords.header.frame_id == FRAME_ID
    assert all(np.isfinite(estimate_arrays_from_trajectory(coords)[1]))
    shared.spin_until(lambda: f'({reason})' in shared.proc.stderr(), 10.0, 'the warning')
    assert 'Traceback' not in shared.proc.stderr()


def test_drop_warnings_are_throttled(shared, trial):
    first, *bad, good = clouds(trial[60:67], stream_start(7))
    shared.send(first)
    before = shared.diagnostics_after()
    for cloud in bad:                     # five in a row, within a millisecond or so
        cloud.is_bigendian = True
        shared.publish(cloud)
    shared.send(good)
    after = shared.diagnostics_after(
        condition=lambda d: d['frames_published'] > before['frames_published'])
    dropped = after['dropped.endianness'] - before['dropped.endianness']
    lines = [ln for ln in shared.proc.stderr().splitlines() if '(endianness)' in ln]
    assert dropped >= 2 and len(lines) == 1
    assert after['frames_dropped'] - before['frames_dropped'] == dropped


# -- parameters ---------------------------------------------------------------------------
def test_set_parameters_accepted(shared, trial):
    before = shared.diagnostics_after()
    result, = shared.set_params({'smoother.gamma': 2.0})
    try:
        assert result.successful, result.reason
        assert shared.get_param('smoother.gamma') == 2.0
        frames = clouds(trial[:40], stream_start(40))
        for cloud in frames:
            shared.send(cloud)
        check_stream(shared, frames, offline(frames, {'smoother.gamma': 2.0}))
        after = shared.diagnostics_after()
        assert after['parameter_changes'] == before['parameter_changes'] + 1
    finally:
        assert shared.set_params({'smoother.gamma': 3.5})[0].successful


def test_set_model_reloads_it(shared, trial, tmp_path):
    data = yaml.safe_load((ROOT / 'config' / 'fourbar.yaml').read_text())
    data['name'] = 'fourbar_copy'
    path = tmp_path / 'copy.yaml'
    path.write_text(yaml.safe_dump(data))
    result, = shared.set_params({'model': str(path)})
    try:
        assert result.successful, result.reason
        assert shared.diagnostics_after()['model'] == 'fourbar_copy'
        frames = clouds(trial[:20], stream_start(20))
        for cloud in frames:
            shared.send(cloud)
        check_stream(shared, frames, offline(frames, {'model': str(path)}), path)
    finally:
        assert shared.set_params({'model': 'fourbar.yaml'})[0].successful


def test_parameters_declared_with_descriptors(shared):
    request = DescribeParameters.Request(names=list(SPEC))
    descriptors = shared.call(shared.describe_client, request).descriptors
    assert [d.name for d in descriptors] == list(SPEC)
    for d in descriptors:
        assert d.description == SPEC[d.name][1]
    by_name = {d.name: d for d in descriptors}
    gamma = by_name['smoother.gamma'].floating_point_range[0]
    assert (gamma.from_value, gamma.to_value) == (0.5, 1e6)
    assert by_name['qos_depth'].integer_range[0].from_value == 1
    assert by_name['qos_depth'].read_only and not by_name['smoother.gamma'].read_only


def test_calibration_from_the_stream(shared, trial, tmp_path):
    """A model with open lengths: the first calibration.frames frames calibrate it."""
    data = yaml.safe_load((ROOT / 'config' / 'fourbar.yaml').read_text())
    data['links'][1][2] = None   # the coupler length is calibrated
    path = tmp_path / 'open.yaml'
    path.write_text(yaml.safe_dump(data))
    before = shared.diagnostics_after()
    assert shared.set_params({'calibration.frames': 10})[0].successful
    try:
        result, = shared.set_params({'model': str(path)})
        assert result.successful, result.reason
        frames = clouds(trial[:30], stream_start(30))
        for cloud in frames[:10]:
            shared.send_bad(cloud, 'calibrating')
        for cloud in frames[10:]:
            shared.send(cloud)
        check_stream(shared, frames[10:], offline(frames, {'calibration.frames': 10,
                                                           'model': str(path)}), path)
        after = shared.diagnostics_after()
        assert after['dropped.calibrating'] - before['dropped.calibrating'] == 10
    finally:
        assert shared.set_params({'model': 'fourbar.yaml'})[0].successful
        assert shared.set_params({'calibration.frames': 0})[0].successful


def offline_pushed(frames, overrides):
    """What `Pipeline.push` gives for the same clouds (held frames included): stamp -> Estimate."""
    params = load_params(PARAMS_FILE, overrides)
    model = load_model(params.model_path())
    pipe, out = Pipeline(model, params), {}
    for cloud in frames:
        key = stamp_to_ns(cloud.header.stamp)
        for est in pipe.push(stamp_to_sec(cloud.header.stamp),
                             markers_from_cloud(cloud, model.n_markers), tag=key):
            out[est.tag] = est
    return out


def publish_paced(graph, frames):
    """Publish frames one by one, spinning a little after each (no queue overflow)."""
    for cloud in frames:
        graph.publish(cloud)
        for _ in range(3):
            graph.executor.spin_once(timeout_sec=0.005)


CAUSAL = {'method': 'kcp', 'smoother.lag_frames': 0, 'smoother.cutoff_hz': 0.0,
          'kalman.measurement_noise': 'auto', 'kalman.process_noise': 'auto'}


def set_or_fail(graph, values):
    results = graph.set_params(values)
    assert all(r.successful for r in results), [r.reason for r in results]


def test_ekf_with_a_lag_over_dds(shared, trial):
    """Frame n - 5 comes out, with frame n - 5's stamp, once frame n is in: as Pipeline.push."""
    overrides = {'method': 'ekf', 'smoother.lag_frames': 5,
                 'kalman.measurement_noise': 0.05, 'kalman.process_noise': 1.2}
    try:
        set_or_fail(shared, overrides)
        frames = clouds(trial[:60], stream_start(60))
        expected = offline_pushed(frames, overrides)
        assert len(expected) == 55
        publish_paced(shared, frames)
        check_stream(shared, frames[:55], expected)
        shared.spin_until(lambda: False, 0.3, 'nothing', fail=False)
        assert not any(stamp_to_ns(c.header.stamp) in shared.coordinates for c in frames[55:])
        after = shared.diagnostics_after()
        assert after['lag_frames'] == 5
        assert after['ekf.restarts'] == 0 and after['ekf.repartitions'] == 0
    finally:
        set_or_fail(shared, CAUSAL)


def test_auto_cutoff_over_dds(shared, trial):
    """'auto' holds the first tuning.frames (100) frames, then publishes them all."""
    overrides = {'smoother.cutoff_hz': 'auto'}
    try:
        set_or_fail(shared, overrides)
        frames = clouds(trial[:110], stream_start(110))
        expected = offline_pushed(frames, overrides)
        publish_paced(shared, frames[:60])
        holding = shared.diagnostics_after()
        assert holding['auto'] == 'smoother.cutoff_hz'
        assert holding['auto.state'] == 'holding frames (60 of 100)'
        assert not any(stamp_to_ns(c.header.stamp) in shared.coordinates for c in frames[:60])
        publish_paced(shared, frames[60:])
        check_stream(shared, frames, expected)
        chosen = shared.diagnostics_after(condition=lambda d: d['auto.state'] == 'chosen')
        tuned = Pipeline(load_model(load_params(PARAMS_FILE).model_path()),
                         load_params(PARAMS_FILE, overrides))
        tuned.run(np.array([stamp_to_sec(c.header.stamp) for c in frames]),
                  np.array([markers_from_cloud(c, 2) for c in frames]))
        assert chosen['auto.smoother.cutoff_hz'] == tuned.tuned['smoother.cutoff_hz']
        assert chosen['auto.smoother.damping'] == tuned.tuned['smoother.damping']
    finally:
        set_or_fail(shared, CAUSAL)


@pytest.mark.parametrize('name, value, says', [
    ('smoother.beta', 1.0, 'smoother.beta: 1.0 is outside the stability region'),
    ('smoother.gamma', 0.3, 'smoother.gamma out of range'),
    ('projection.penalty', 0.0, 'projection.penalty: must be in (0, 1e12]'),
    ('method', 'fast', 'method: must be one of'),
    ('model', 'missing.yaml', "'missing.yaml' not found"),
    ('smoother.max_gap', 1, 'Wrong parameter type'),
    ('qos_depth', 20, 'read-only'),
])
def test_set_parameters_rejected(shared, trial, name, value, says):
    old = shared.get_param(name)
    before = shared.diagnostics_after()
    result, = shared.set_params({name: value})
    assert not result.successful
    assert says in result.reason
    assert shared.get_param(name) == old
    shared.send(clouds(trial[:1], stream_start(1))[0])   # still running, same parameters
    after = shared.diagnostics_after()
    assert after['parameter_changes'] == before['parameter_changes']


@pytest.mark.parametrize('override, says', [
    ('smoother.beta:=1.0', 'smoother.beta: 1.0 is outside the stability region'),
    ('projection.penalty:=-1.0', 'projection.penalty: must be in (0, 1e12], got -1.0'),
    ('qos_depth:=2.5', 'qos_depth: must be of type int, got 2.5'),
    ('model:=missing.yaml', "model: 'missing.yaml' not found"),
])
def test_invalid_parameters_refused_at_start(tmp_path, override, says):
    name, value = override.split(':=')
    if name == 'qos_depth':
        # rcl keeps a file's value when a later -p gives another type: put it in the file
        params = tmp_path / 'bad.yaml'
        params.write_text(f'/**:\n  ros__parameters:\n    {name}: {value}\n')
        proc = NodeProcess(tmp_path, new_domain(), params_file=params)
    else:
        proc = NodeProcess(tmp_path, new_domain(), '-p', override)
    try:
        assert proc.wait() == 2
    finally:
        proc.kill()
    stderr = proc.stderr()
    assert says in stderr
    assert 'Traceback' not in stderr


def test_unreadable_parameters_file_refused_at_start(tmp_path):
    proc = NodeProcess(tmp_path, new_domain(), params_file=tmp_path / 'missing.yaml')
    try:
        assert proc.wait() == 2
    finally:
        proc.kill()
    stderr = proc.stderr()
    assert "Couldn't parse params file" in stderr and 'missing.yaml' in stderr
    assert 'Traceback' not in stderr


def test_parameters_file_documents_every_parameter():
    """config/kc_node.yaml: every parameter of SPEC at its default, each with a comment."""
    assert load_params(PARAMS_FILE).as_dict() == {k: v[0] for k, v in SPEC.items()}
    lines = PARAMS_FILE.read_text().splitlines()
    section = yaml.safe_load(PARAMS_FILE.read_text())['/**']['ros__parameters']
    leaves = [k for k, v in section.items() if not isinstance(v, dict)] + \
        [k for v in section.values() if isinstance(v, dict) for k in v]
    assert len(leaves) == len(SPEC)
    for key in leaves:
        row = next(i for i, ln in enumerate(lines) if ln.strip().startswith(f'{key}:'))
        assert '#' in lines[row] or lines[row - 1].strip().startswith('#'), key


# -- names and shutdown ---------------------------------------------------------------------
def test_namespace_and_sigint(tmp_path, trial):
    domain = new_domain()
    proc = NodeProcess(tmp_path, domain, '-r', '__ns:=/subject1', '-p', 'diagnostics_period:=0.2')
    graph = Graph(domain, ns='/subject1', proc=proc)
    try:
        graph.connect()
        graph.spin_until(lambda: graph.diagnostics, 20.0, 'diagnostics')   # spinning
        node = graph.node
        assert ('kc_node', '/subject1') in node.get_node_names_and_namespaces()
        pubs = {n for n, _ in node.get_publisher_names_and_types_by_node('kc_node', '/subject1')}
        subs = {n for n, _ in node.get_subscriber_names_and_types_by_node('kc_node', '/subject1')}
        assert {'/subject1/' + n for n in OUTPUTS} | {'/diagnostics'} <= pubs
        assert '/subject1/markers' in subs and '/markers' not in subs
        assert graph.diagnostics[-1]['hardware_id'] == '/subject1/markers'
        assert graph.send(clouds(trial[:1], stream_start(1))[0]).header.frame_id == FRAME_ID
        code, stderr = proc.stop(signal.SIGINT)
    finally:
        graph.close()
        proc.kill()
    assert code == 0
    assert 'Traceback' not in stderr


def test_own_params_file_remap_and_sigterm(tmp_path):
    """A relative model path resolves against the parameters file's folder first."""
    model = yaml.safe_load((ROOT / 'config' / 'fourbar.yaml').read_text())
    (tmp_path / 'subject2.yaml').write_text(yaml.safe_dump(dict(model, name='subject2')))
    params = yaml.safe_load(PARAMS_FILE.read_text())
    params['/**']['ros__parameters'].update(model='subject2.yaml', diagnostics_period=0.2)
    (tmp_path / 'own.yaml').write_text(yaml.safe_dump(params))
    domain = new_domain()
    proc = NodeProcess(tmp_path, domain, '-r', 'markers:=/mocap/subject2',
                       params_file=tmp_path / 'own.yaml')
    graph = Graph(domain, markers_topic='/mocap/subject2', proc=proc)
    try:
        graph.connect()
        graph.spin_until(lambda: graph.diagnostics, 20.0, 'diagnostics')   # spinning
        assert graph.diagnostics[-1]['hardware_id'] == '/mocap/subject2'
        assert graph.diagnostics[-1]['model'] == 'subject2'
        code, stderr = proc.stop(signal.SIGTERM)
    finally:
        graph.close()
        proc.kill()
    assert code == 0
    assert 'Traceback' not in stderr
