"""
The node's parameters as ROS gives them: required ``model``, the sections of a parameters
file that reach a node (its name, its namespaced name, ``/**``), undeclared parameters
(ignored with one warning), ``qos_overrides``, and a quiet end on repeated Ctrl-C.
"""

import signal
import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import parameter_value_to_python
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rcl_interfaces.srv import GetParameters

from ros2_tools import call_answered
from test_node import NodeProcess, new_domain, PARAMS_FILE, ROOT

FOURBAR = ROOT / 'config' / 'fourbar.yaml'
REQUIRED = ("kc_node: not starting: parameter 'model' is required "
            "(e.g. -p model:=config/fourbar.yaml)")


class Side:
    """A test node in the node's domain: graph queries and parameter reads."""

    def __init__(self, domain):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('kc_params_test', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)

    def wait_for(self, condition, what, timeout=30.0, fail=True):
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                if not fail:
                    return False
                raise AssertionError(f'timed out after {timeout} s waiting for {what}')
            self.executor.spin_once(timeout_sec=0.05)
        return True

    def get(self, node_name, names, attempts=4):
        client = self.node.create_client(GetParameters, f'{node_name}/get_parameters')
        self.wait_for(client.service_is_ready, f'{node_name}/get_parameters')
        answer = call_answered(client, GetParameters.Request(names=names), lambda done, t:
                               self.wait_for(done, 'get_parameters', t, fail=False), 10.0,
                               attempts)
        return [parameter_value_to_python(v) for v in answer.values]

    def endpoints(self, topic, subscriptions):
        info = self.node.get_subscriptions_info_by_topic if subscriptions else \
            self.node.get_publishers_info_by_topic
        self.wait_for(lambda: [e for e in info(topic) if e.node_name != 'kc_params_test'],
                      f'an endpoint on {topic}')
        return [e for e in info(topic) if e.node_name != 'kc_params_test']


@pytest.fixture
def run(tmp_path):
    """Start node processes (``run(*ros_args, params_file=...)``); kill them at the end."""
    procs, sides = [], []

    def start(*args, params_file=PARAMS_FILE):
        domain = new_domain()
        procs.append(NodeProcess(tmp_path, domain, *args, params_file=params_file))
        sides.append(Side(domain))
        return procs[-1], sides[-1]
    yield start
    for side in sides:
        side.close()
    for proc in procs:
        proc.kill()


def write(path, text):
    path.write_text(text)
    return path


def test_model_is_required(tmp_path):
    params = write(tmp_path / 'no_model.yaml', '/**:\n  ros__parameters:\n    method: kc\n')
    proc = NodeProcess(tmp_path, new_domain(), params_file=params)
    try:
        assert proc.wait() == 2
    finally:
        proc.kill()
    assert proc.stderr().strip().splitlines() == [REQUIRED]


@pytest.mark.parametrize('section, ns', [('/s1/kc_left', '/s1'), ('/**', '/s1'),
                                         ('kc_left', '/'), ('/kc_left', '/')])
def test_file_sections_reach_the_renamed_node(tmp_path, run, section, ns):
    """A section for the node's full name or every node; others' keys warn once."""
    params = write(tmp_path / 'shared.yaml', (
        f"{section}:\n  ros__parameters:\n    model: {FOURBAR}\n    method: kc\n"
        "    smoother:\n      gamma: 2.0\n"
        "    camera_rate: 100.0\n"   # for another node: not ours, ignored
        "/s1/other_node:\n  ros__parameters:\n    model: none.yaml\n    exposure: 3\n"))
    proc, side = run('-r', f'__ns:={ns}', '-r', '__node:=kc_left', params_file=params)
    assert side.get(f'{ns.rstrip("/")}/kc_left', ['model', 'method', 'smoother.gamma']) == [
        str(FOURBAR), 'kc', 2.0]
    assert proc.proc.poll() is None
    side.wait_for(lambda: 'undeclared' in proc.stderr(), 'the warning', 10.0)
    warnings = [ln for ln in proc.stderr().splitlines() if 'undeclared' in ln]
    assert len(warnings) == 1 and 'camera_rate' in warnings[0]
    assert 'exposure' not in proc.stderr() and 'qos_overrides' not in warnings[0]


def test_a_relative_section_is_not_namespaced(tmp_path):
    """rcl reads ``kc_left:`` as ``/kc_left``: it misses /s1/kc_left, which then says why."""
    params = write(tmp_path / 'relative.yaml',
                   f'kc_left:\n  ros__parameters:\n    model: {FOURBAR}\n')
    proc = NodeProcess(tmp_path, new_domain(), '-r', '__ns:=/s1', '-r', '__node:=kc_left',
                       params_file=params)
    try:
        assert proc.wait() == 2
    finally:
        proc.kill()
    assert proc.stderr().strip().splitlines() == [REQUIRED]


@pytest.mark.parametrize('reliability', ['best_effort', 'reliable'])
def test_qos_overrides(run, reliability):
    """qos_overrides./TOPIC.(subscription|publisher).POLICY, declared read-only at start."""
    proc, side = run(
        '-p', f'qos_overrides./markers.subscription.reliability:={reliability}',
        '-p', 'qos_overrides./markers.subscription.depth:=7',
        '-p', 'qos_overrides./joint_states.publisher.durability:=transient_local',
        '-p', 'qos_overrides./consistent/markers.publisher.reliability:=best_effort')
    sub, = side.endpoints('/markers', subscriptions=True)
    assert sub.qos_profile.reliability == getattr(ReliabilityPolicy, reliability.upper())
    assert sub.qos_profile.durability == DurabilityPolicy.VOLATILE
    joints, = side.endpoints('/joint_states', subscriptions=False)
    assert joints.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
    points, = side.endpoints('/consistent/markers', subscriptions=False)
    assert points.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
    names = ['qos_overrides./markers.subscription.depth',
             'qos_overrides./markers.subscription.durability']
    assert side.get('/kc_node', names) == [7, 'volatile']
    assert 'undeclared' not in proc.stderr()


def test_repeated_sigint_during_the_clean_up_ends_with_0(run):
    """ros2 launch sends SIGINT after the terminal's: every further one is ignored."""
    proc, side = run()
    side.endpoints('/markers', subscriptions=True)   # running
    proc.started()        # this process's node, not an endpoint left by an earlier one
    proc.proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 30.0
    while proc.proc.poll() is None and time.monotonic() < deadline:
        proc.proc.send_signal(signal.SIGINT)
        time.sleep(0.0005)
    assert proc.wait() == 0
    assert 'KeyboardInterrupt' not in proc.stderr() and 'Traceback' not in proc.stderr()
