"""
kc_node against hostile parameter values and files: refused with a reason, never a crash.

One node process (its own ROS_DOMAIN_ID from the block of test_node.py) takes every
parameter of the table set to hostile values through the parameter service, and still
publishes, for one stream of frames pushed between the refusals, exactly what the offline
pipeline gives with the parameters it kept. The start-up tests run kc_node on bad files:
exit status 2 and one line on stderr, no traceback (unless asked for).
"""

import math
import os
from pathlib import Path
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
import yaml

from kc_ros import load_model, load_params, Pipeline
from kc_ros.core.params import PARAMS, TABLE
from kc_ros.core.yaml_files import MAX_BYTES
from kc_ros.ros import node as kc_node
from test_node import (check_stream, clouds, Graph, new_domain, NodeProcess, offline,
                       PARAMS_FILE, publish_paced, ROOT, stream_start)

# lark (under rosidl type support) imports the deprecated sre_parse/sre_constants
pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

FOURBAR = yaml.safe_load((ROOT / 'config' / 'fourbar.yaml').read_text())
HUGE = 'x' * 100_000
NUMBERS = [1.0e308, -1.0e308, math.inf, -math.inf, math.nan, 2**62, -2**62, True, HUGE,
           [1.0, 2.0], 'auto ']


@pytest.fixture(scope='module', autouse=True)
def warm_numba_cache():
    """Compile (or load) the numba kernels here once, so node processes start in ~1 s."""
    params = load_params(PARAMS_FILE)
    pipe = Pipeline(load_model(params.model_path()), params)
    for k in range(3):
        pipe.step(0.01 * k, np.array([[2.0, 0.02 * k, 0.0], [7.0, 4.0, 0.0]]))


def bad_model_files(folder):
    """Model files that reached a traceback (a list among the links, latin-1) and worse."""
    folder = Path(folder)
    links = dict(FOURBAR, links=[['A', ['P1'], 2.0]] + FOURBAR['links'][1:])
    (folder / 'list_link.yaml').write_text(yaml.safe_dump(links))
    text = (ROOT / 'config' / 'fourbar.yaml').read_text().replace('fourbar', 'fourb\xe9r')
    (folder / 'latin1.yaml').write_bytes(text.encode('latin-1'))
    (folder / 'bomb.yaml').write_text(
        'a: &a [x, x, x, x, x, x, x, x, x]\n' + ''.join(
            f'{c}: &{c} [{", ".join([f"*{p}"] * 9)}]\n' for p, c in zip('abcdefgh', 'bcdefghi')))
    (folder / 'deep.yaml').write_text('name: ' + '[' * 5000 + ']' * 5000 + '\n')
    (folder / 'mixed_keys.yaml').write_text(
        yaml.safe_dump(dict(FOURBAR, fixed={'A': [0.0, 0.0], 1: [10.0, 0.0]}), sort_keys=False))
    (folder / 'huge.yaml').write_text('#' * (MAX_BYTES + 10))
    (folder / 'a_folder').mkdir()
    return [str(folder / name) for name in ('list_link.yaml', 'latin1.yaml', 'bomb.yaml',
                                            'deep.yaml', 'mixed_keys.yaml', 'huge.yaml',
                                            'a_folder', 'missing.yaml')]


def hostile_values(folder):
    """(name, value) of every parameter set to values it must refuse."""
    out = []
    for p in TABLE:
        if p.type is list:   # names: repeated, empty, of no model marker; other types
            values = [['P1', 'P1'], [''], ['X9'], 'P1', 5, [1.5]]
        elif p.type is str:
            values = ['' if not p.empty else 'missing.yaml', HUGE, 5, 1.5, True, ['kcp']]
            values += bad_model_files(folder) + [HUGE + '.yaml', '/dev/zero'] \
                if p.name == 'model' else ['kcpx', 'KCP']
        else:
            values = NUMBERS + [p.high * 2 if p.type is int else p.high * 1.5,
                                p.low - 1 if p.type is int else p.low - 1.0]
        out += [(p.name, v) for v in values]
    return out


@pytest.fixture(scope='module')
def hostile_node(tmp_path_factory, trial):
    domain = new_domain()
    proc = NodeProcess(tmp_path_factory.mktemp('hostile'), domain, '-p',
                       'diagnostics_period:=0.2')
    graph = Graph(domain, proc=proc)
    try:
        graph.connect()
        for cloud in clouds(trial[:5], stream_start(5)):   # until every reader matched
            graph.send(cloud)
        graph.spin_until(lambda: graph.diagnostics, 20.0, 'diagnostics')
        yield graph
    finally:
        graph.close()
        proc.kill()


def test_hostile_parameter_values_are_refused(hostile_node, trial, tmp_path):
    """Every hostile set is refused with a reason; outputs stay those of the kept pipeline."""
    graph = hostile_node
    graph.reset_stream()
    before = graph.diagnostics_after()
    cases = hostile_values(tmp_path)
    frames = clouds(trial[:len(PARAMS) * 2], stream_start(len(PARAMS) * 2))
    pushed, kept = [], {p.name: graph.get_param(p.name) for p in TABLE}
    start = time.monotonic()
    for k, p in enumerate(TABLE):
        for name, value in [c for c in cases if c[0] == p.name]:
            result, = graph.set_params({name: value})
            shown = repr(value)[:60]
            assert not result.successful, (name, shown)
            assert result.reason and len(result.reason) <= 1100, (name, shown, result.reason)
            assert graph.proc.proc.poll() is None, (name, shown, graph.proc.stderr()[-2000:])
        assert graph.get_param(p.name) == kept[p.name], p.name   # alive, answers, kept
        for cloud in frames[2 * k:2 * k + 2]:   # and the old pipeline goes on
            graph.send(cloud)
            pushed.append(cloud)
    check_stream(graph, pushed, offline(pushed))
    after = graph.diagnostics_after(condition=lambda d: d['frames_published']
                                    >= before['frames_published'] + len(pushed))
    assert after['parameter_changes'] == before['parameter_changes']
    assert after['frames_published'] - before['frames_published'] == len(pushed)
    assert after['dropped.internal_error'] == before['dropped.internal_error']
    assert after['frames_dropped'] == before['frames_dropped']
    assert 'Traceback' not in graph.proc.stderr()
    assert time.monotonic() - start < 60.0


def test_diagnostics_rate_is_capped(hostile_node, trial):
    """A period of 1e-6 s gives /diagnostics after each frame, not a flood."""
    graph = hostile_node
    result, = graph.set_params({'diagnostics_period': 1e-6})
    assert result.successful, result.reason
    try:
        graph.diagnostics_after()   # the new timer runs
        n0 = len(graph.diagnostics)
        graph.spin_until(lambda: False, 1.0, 'nothing', fail=False)
        idle = len(graph.diagnostics) - n0
        assert 3 <= idle <= 20       # every 0.1 s when no frame comes (a flood: thousands)
        frames = clouds(trial[:30], stream_start(30))
        n0 = len(graph.diagnostics)
        started = time.monotonic()
        publish_paced(graph, frames)
        graph.spin_until(lambda: False, 0.3, 'the last ones', fail=False)
        seconds = time.monotonic() - started
        busy = len(graph.diagnostics) - n0
        assert busy <= len(frames) + 10 * seconds + 5
        assert busy >= len(frames) // 2   # about one per frame
    finally:
        assert graph.set_params({'diagnostics_period': 0.2})[0].successful


def run_node(folder, params_file, *before_ros_args, env=None):
    """kc_node on a parameters file until it exits; (status, stderr)."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get('PYTHONPATH')) if p)
    env = dict(os.environ, ROS_DOMAIN_ID=str(new_domain()), PYTHONPATH=path,
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', **(env or {}))
    done = subprocess.run([sys.executable, '-m', 'kc_ros.ros.node', *before_ros_args,
                           '--ros-args', '--params-file', str(params_file)], cwd=folder,
                          env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                          text=True, timeout=60)
    return done.returncode, done.stderr


def params_file(folder, **values):
    data = yaml.safe_load(PARAMS_FILE.read_text())
    data['/**']['ros__parameters'].update(values)
    path = Path(folder) / 'bad_params.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize('case', ['model_with_a_list', 'too_large', 'debug'])
def test_bad_files_at_start_give_one_line(tmp_path, case):
    models = bad_model_files(tmp_path)
    if case == 'too_large':
        path = params_file(tmp_path)
        path.write_text(path.read_text() + '#' * (MAX_BYTES + 1) + '\n')
        says = f'{path}: parameters file is too large'
    else:
        path = params_file(tmp_path, model=models[0])
        says = f'{models[0]}: '
    status, stderr = run_node(tmp_path, path, *(['--debug'] if case == 'debug' else []))
    assert status == 2, stderr[-2000:]
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert lines[-1].startswith(f'kc_node: not starting: {says}'), stderr[-2000:]
    if case == 'debug':
        assert 'Traceback' in stderr
    else:
        assert len(lines) == 1 and 'Traceback' not in stderr, stderr[-2000:]


def test_usage_errors_exit_2(capsys):
    assert kc_node.main(['kc_node', '--frobnicate', '--ros-args']) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("kc_node: not starting: unknown argument "
                                               "'--frobnicate' (usage: kc_node [--debug]")
    assert kc_node.main(['kc_node', '--help']) == 0
    assert 'usage: kc_node' in capsys.readouterr().out


@pytest.fixture
def node_here():
    """A KcNode in this process (its own context and domain), for its callbacks."""
    context = Context()
    rclpy.init(context=context, domain_id=new_domain())
    node = kc_node.KcNode(context=context,
                          parameter_overrides=[Parameter('model', value='fourbar.yaml')])
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)


class Sink:
    """Stands for a publisher: keeps what is published, or raises."""

    def __init__(self, fail=False):
        self.messages, self.fail = [], fail

    def publish(self, msg):
        if self.fail:
            raise RuntimeError('publisher gone')
        self.messages.append(msg)


def test_callbacks_catch_everything(node_here, trial, monkeypatch):
    """An exception in any callback is counted and shown, or refuses the change: never raised."""
    node = node_here
    cloud = clouds(trial[:1], stream_start(1))[0]

    def broken(est, wanted=None):
        raise ValueError('cannot convert')
    monkeypatch.setattr(node, '_messages', broken)
    node._on_markers(cloud, {'publication_sequence_number': 1})
    assert node._stream.dropped == {'internal_error': 1}
    assert 'publishing a frame' in node._fault and 'cannot convert' in node._fault
    node._pub['/diagnostics'] = sink = Sink()
    node._diagnose()
    status, = sink.messages[-1].status
    values = {kv.key: kv.value for kv in status.values}
    assert 'cannot convert' in values['internal_error.last']
    assert values['dropped.internal_error'] == '1' and status.level == b'\x02'   # ERROR
    node._pub['/diagnostics'] = Sink(fail=True)
    node._diagnose()
    assert node._fault.startswith('diagnostics: ') and 'publisher gone' in node._fault
    monkeypatch.setattr(node._stream, 'collect', lambda: 1 / 0)
    node._collect()
    assert 'ZeroDivisionError' in node._fault

    def no_pipeline(*args, **kwargs):
        raise RuntimeError('no memory for it')
    monkeypatch.setattr(kc_node, 'Pipeline', no_pipeline)
    timers, timer = len(list(node.timers)), node._timer
    result = node._on_set_parameters([Parameter('smoother.gamma', value=2.0),
                                      Parameter('diagnostics_period', value=0.5)])
    assert not result.successful
    assert 'cannot be applied' in result.reason and 'no memory for it' in result.reason
    assert node._params['smoother.gamma'] == 3.5 and node._params['diagnostics_period'] == 1.0
    assert node._timer is timer and len(list(node.timers)) == timers   # no timer leaked


class Subscribed(Sink):
    """A publisher with a number of subscribers."""

    def __init__(self, count):
        super().__init__()
        self.count = count

    def get_subscription_count(self):
        return self.count


def test_outputs_nobody_subscribes_to_are_not_encoded(node_here, trial):
    from rclpy.serialization import deserialize_message
    from trajectory_msgs.msg import JointTrajectory
    from visualization_msgs.msg import Marker, MarkerArray
    node = node_here
    listened = {'consistent/coordinates', 'consistent/skeleton'}
    pubs = {name: Subscribed(int(name in listened)) for name, _ in node._outputs}
    assert listened < set(pubs) and len(pubs) == 9
    node._outputs = list(pubs.items())
    node._pub.update(pubs)
    encoded = []
    real = node._messages

    def spy(est, wanted=None):
        out = real(est, wanted)
        encoded.append([name for name, _ in out])
        return out
    node._messages = spy
    frames = clouds(trial[:3], stream_start(1))
    for k, cloud in enumerate(frames):
        node._on_markers(cloud, {'publication_sequence_number': k + 1})
    assert encoded == [['consistent/coordinates', 'consistent/skeleton']] * 3
    for name, pub in pubs.items():
        assert len(pub.messages) == (3 if name in listened else 0), name
    first = deserialize_message(pubs['consistent/skeleton'].messages[0], MarkerArray)
    assert first.markers[0].action == Marker.DELETEALL    # the first skeleton encoded
    coords = [deserialize_message(m, JointTrajectory) for m in pubs['consistent/coordinates']
              .messages]
    assert [c.header.stamp for c in coords] == [c.header.stamp for c in frames]
    pubs['consistent/velocities'].count = 2               # a subscriber joins
    node._on_markers(clouds(trial[3:4], stream_start(1))[0], {'publication_sequence_number': 4})
    assert encoded[-1] == ['consistent/velocities', 'consistent/coordinates',
                           'consistent/skeleton']


def test_an_output_kept_for_late_joiners_is_published_without_subscribers(trial):
    context = Context()
    rclpy.init(context=context, domain_id=new_domain())
    node = kc_node.KcNode(context=context, parameter_overrides=[
        Parameter('model', value='fourbar.yaml'),
        Parameter('qos_overrides./joint_states.publisher.durability', value='transient_local')])
    try:
        assert node._kept == {'joint_states'}
        pubs = {name: Subscribed(0) for name, _ in node._outputs}
        node._outputs = list(pubs.items())
        node._pub.update(pubs)
        for k, cloud in enumerate(clouds(trial[:2], stream_start(2))):
            node._on_markers(cloud, {'publication_sequence_number': k + 1})
        assert {name: len(p.messages) for name, p in pubs.items() if p.messages} == \
            {'joint_states': 2}
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
