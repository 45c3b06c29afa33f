"""
The ``ros2`` command line against a running kc_node, as a user inspects and tunes it.

One node for the module: ``ros2 launch kc_ros kc_node.launch.py namespace:=s1``, the
package found through the prefix of `ros2_tools.make_prefix`, in its own ROS_DOMAIN_ID.
The ``ros2`` commands run without the daemon (``--no-daemon``: none is left behind) and
concurrently, since each one waits for discovery. ``ros2 param set`` exits with status 0
when the node refuses the value too: its output tells.
Skipped, with the reason, where the ROS 2 tools of ../shared/ros2 are not installed.
"""

import subprocess

import pytest

from ros2_tools import Launch, make_prefix, MISSING, new_domain, ros_env, Side, warm_kernels

pytestmark = [pytest.mark.skipif(MISSING is not None, reason=MISSING or ''),
              pytest.mark.filterwarnings(
                  r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')]

NODE = '/s1/kc_node'
LIST = ['--no-daemon', '--spin-time', '3']          # graph verbs wait this long, always
CALL = ['--no-daemon', '--spin-time', '0.5', '--timeout', '20']   # param verbs: up to 20 s


def run_all(commands, env, timeout=60.0):
    """Run the ``ros2 ...`` commands concurrently: name -> (exit status, stdout + stderr)."""
    procs = {name: subprocess.Popen(['ros2', *argv], env=env, stdin=subprocess.DEVNULL,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True)
             for name, argv in commands.items()}
    out = {}
    try:
        for name, proc in procs.items():
            text, _ = proc.communicate(timeout=timeout)
            out[name] = (proc.returncode, text)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return out


@pytest.fixture(scope='module')
def graph(tmp_path_factory):
    """The running node and the output of a first round of commands, run together."""
    warm_kernels()
    folder = tmp_path_factory.mktemp('ros2_cli')
    domain = new_domain()
    env = ros_env(domain, make_prefix(folder))
    launch = Launch(['kc_ros', 'kc_node.launch.py', 'namespace:=s1'], env, folder)
    side = Side(domain)
    try:
        sub = side.listen('/s1/consistent/markers')
        if not side.spin_until(lambda: sub.get_publisher_count() > 0, 60.0):
            raise AssertionError(f'{NODE} did not come up: {launch.output()}')
        first = run_all({
            'topics': ['topic', 'list', '-t', *LIST],
            'nodes': ['node', 'list', *LIST],
            'method': ['param', 'get', NODE, 'method', *CALL],
            'set': ['param', 'set', NODE, 'outliers.threshold', '0.05', *CALL],
            'out_of_range': ['param', 'set', NODE, 'outliers.threshold', '-1.0', *CALL],
            'int_for_float': ['param', 'set', NODE, 'outliers.threshold', '5', *CALL],
            'bad_method': ['param', 'set', NODE, 'method', 'nope', *CALL],
            'unknown_node': ['param', 'get', '/s9/kc_node', 'method', '--no-daemon',
                             '--spin-time', '1', '--timeout', '3']}, env)
        yield {'env': env, 'launch': launch, 'first': first}
    finally:
        side.close()
        launch.kill()


def test_topic_list_shows_the_namespaced_topics(graph):
    status, text = graph['first']['topics']
    assert status == 0, text
    lines = set(text.splitlines())
    for topic, kind in [('/s1/markers', 'sensor_msgs/msg/PointCloud2'),
                        ('/s1/consistent/markers', 'sensor_msgs/msg/PointCloud2'),
                        ('/s1/consistent/velocities', 'sensor_msgs/msg/PointCloud2'),
                        ('/s1/consistent/accelerations', 'sensor_msgs/msg/PointCloud2'),
                        ('/s1/consistent/coordinates', 'trajectory_msgs/msg/JointTrajectory'),
                        ('/s1/joint_states', 'sensor_msgs/msg/JointState'),
                        ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray')]:
        assert f'{topic} [{kind}]' in lines, text


def test_node_list(graph):
    status, text = graph['first']['nodes']
    assert status == 0, text
    for _ in range(3):   # on a loaded machine the node's graph entry can come after 3 s
        if NODE in text.split():
            break
        status, text = run_all({'nodes': ['node', 'list', '--no-daemon', '--spin-time',
                                          '6']}, graph['env'])['nodes']
        assert status == 0, text
    assert NODE in text.split(), text


def test_param_get(graph):
    assert graph['first']['method'] == (0, 'String value is: kcp\n')


def test_param_set_accepted_and_refused(graph):
    first = graph['first']
    assert first['set'] == (0, 'Set parameter successful\n')
    # refused values exit 0 as well; the output gives the node's (or rclpy's) reason
    status, text = first['out_of_range']
    assert status == 0 and text.startswith('Setting parameter failed'), text
    assert 'outliers.threshold' in text and '-1.0' in text, text
    status, text = first['int_for_float']
    assert status == 0 and text.startswith('Setting parameter failed'), text
    assert 'DOUBLE' in text, text
    status, text = first['bad_method']
    assert status == 0 and text.startswith('Setting parameter failed'), text
    assert "method: must be one of" in text and "'nope'" in text, text
    # whatever order the four ran in, only the valid value is in force
    after = run_all({'threshold': ['param', 'get', NODE, 'outliers.threshold', *CALL],
                     'method': ['param', 'get', NODE, 'method', *CALL]}, graph['env'])
    assert after['threshold'] == (0, 'Double value is: 0.05\n')
    assert after['method'] == (0, 'String value is: kcp\n')


def test_unknown_node(graph):
    """The one failure ros2 param reports in its exit status: no such node."""
    status, text = graph['first']['unknown_node']
    assert status != 0 and 'Node not found' in text, text


def test_ctrl_c_stops_launch_and_node(graph):
    status, output = graph['launch'].stop()
    assert status == 0, output
    assert 'process has finished cleanly' in output, output
