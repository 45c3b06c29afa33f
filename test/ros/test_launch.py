"""
The launch files launch/kc_node.launch.py and launch/kc_subjects.launch.py, run for real.

One node: through ``launch.LaunchService`` in this process (``launch_ros`` finds
``kc_node`` in a package prefix made by `ros2_tools.make_prefix`); several: through
``ros2 launch FILE``. Each graph has its own ROS_DOMAIN_ID (`ros2_tools.new_domain`).
Skipped, with the reason, where the ROS 2 tools of ../shared/ros2 are not installed.
"""

import importlib.util
from pathlib import Path
import threading

import pytest
from rcl_interfaces.srv import GetParameters
import yaml

from kc_ros.core.errors import ParamError
from ros2_tools import (call_answered, check_fourbar_outputs, fourbar_markers, Launch,
                        make_prefix, MISSING, new_domain, ros_env, Side, warm_kernels)

pytestmark = [pytest.mark.skipif(MISSING is not None, reason=MISSING or ''),
              # lark (under rosidl and launch) imports the deprecated sre_parse
              pytest.mark.filterwarnings(
                  r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')]

ROOT = Path(__file__).resolve().parents[2]
NODE_LAUNCH = ROOT / 'launch' / 'kc_node.launch.py'
SUBJECTS_LAUNCH = ROOT / 'launch' / 'kc_subjects.launch.py'
FOURBAR = ROOT / 'config' / 'fourbar.yaml'
START_NS = 1_750_000_000 * 10**9


def load_launch_file(path):
    """A launch file as a module (its functions: kc_node, subjects_from_lists, ...)."""
    spec = importlib.util.spec_from_file_location(path.name.split('.')[0], path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope='module', autouse=True)
def kernels():
    warm_kernels()


@pytest.mark.parametrize('path', [NODE_LAUNCH, SUBJECTS_LAUNCH])
def test_every_argument_is_declared_with_a_description(path):
    from launch.actions import DeclareLaunchArgument
    entities = load_launch_file(path).generate_launch_description().entities
    declared = {e.name: e for e in entities if isinstance(e, DeclareLaunchArgument)}
    own = {'model', 'namespace'} if path == NODE_LAUNCH else {'subjects', 'models',
                                                              'subjects_file'}
    expected = own | {'params_file', 'method', 'input_type', 'use_sim_time', 'log_level'}
    assert set(declared) == expected
    for name, arg in declared.items():
        assert len(arg.description) > 10 and 'no description' not in arg.description, name
    # the default parameters file is the package's, found beside the launch folder
    default = ''.join(s.text for s in declared['params_file'].default_value)
    assert Path(default) == ROOT / 'config' / 'kc_node.yaml'


def test_one_node_in_a_namespace_through_launch_service(tmp_path, monkeypatch):
    """namespace:=s1 model:=config/fourbar.yaml: clouds on /s1/markers come out consistent."""
    from launch import LaunchDescription, LaunchService
    from launch.actions import IncludeLaunchDescription
    from launch.launch_description_sources import PythonLaunchDescriptionSource
    domain = new_domain()
    for name, value in ros_env(domain, make_prefix(tmp_path)).items():
        monkeypatch.setenv(name, value)   # launch_ros looks the package up in this process
    service = LaunchService()
    service.include_launch_description(LaunchDescription([IncludeLaunchDescription(
        PythonLaunchDescriptionSource(str(NODE_LAUNCH)),
        launch_arguments={'namespace': 's1', 'model': str(FOURBAR)}.items())]))
    side, result = Side(domain), {}

    def drive():   # LaunchService runs in the main thread only
        try:
            result['stamps'] = side.stream(['/s1'], fourbar_markers(), START_NS)
        except BaseException as exc:
            result['error'] = exc
        finally:
            service.shutdown()

    worker = threading.Thread(target=drive, daemon=True)
    watchdog = threading.Timer(60.0, service.shutdown)
    try:
        worker.start()
        watchdog.start()
        status = service.run()
        worker.join(timeout=30.0)
    finally:
        watchdog.cancel()
        side.close()
    if 'error' in result:
        raise result['error']
    assert status == 0
    check_fourbar_outputs(side.clouds['/s1/consistent/markers'], result['stamps'], START_NS)


def test_two_subjects_through_ros2_launch(tmp_path):
    """subjects:=s1,s2 models:=A,B: a node per namespace, each with its own model."""
    model = yaml.safe_load(FOURBAR.read_text())
    subject2 = tmp_path / 'subject2.yaml'
    subject2.write_text(yaml.safe_dump(dict(model, name='subject2')))
    domain = new_domain()
    launch = Launch([SUBJECTS_LAUNCH, 'subjects:=s1,s2', f'models:={FOURBAR},{subject2}',
                     'method:=kc'], ros_env(domain, make_prefix(tmp_path)), tmp_path)
    side = Side(domain)
    try:
        stamps = side.stream(['/s1', '/s2'], fourbar_markers(), START_NS)
        for ns in ('/s1', '/s2'):
            check_fourbar_outputs(side.clouds[f'{ns}/consistent/markers'], stamps, START_NS)
        assert get_parameters(side, '/s1/kc_node', ['model', 'method']) == [str(FOURBAR), 'kc']
        assert get_parameters(side, '/s2/kc_node', ['model', 'method']) == [str(subject2), 'kc']
        status, output = launch.stop()
    finally:
        side.close()
        launch.kill()
    assert status == 0, output
    assert output.count('process has finished cleanly') == 2, output


def get_parameters(side, node, names, timeout=10.0):
    client = side.node.create_client(GetParameters, f'{node}/get_parameters')
    assert side.spin_until(client.service_is_ready, timeout), f'{node}: no parameter service'
    answer = call_answered(client, GetParameters.Request(names=names), side.spin_until, timeout)
    return [v.string_value for v in answer.values]


# -- the argument handling, without a graph ------------------------------------------------
def test_subjects_from_lists():
    mod = load_launch_file(SUBJECTS_LAUNCH)
    assert mod.subjects_from_lists('s1, s2', 'a.yaml,b.yaml') == {
        's1': {'model': 'a.yaml'}, 's2': {'model': 'b.yaml'}}
    assert mod.subjects_from_lists('s1,s2', 'a.yaml') == {
        's1': {'model': 'a.yaml'}, 's2': {'model': 'a.yaml'}}
    assert mod.subjects_from_lists('s1,s2', '') == {'s1': {}, 's2': {}}
    with pytest.raises(ParamError, match=r'models: 2 model files .* for 3 subjects'):
        mod.subjects_from_lists('s1,s2,s3', 'a.yaml,b.yaml')
    with pytest.raises(ParamError, match=r"subjects: 's1' is given twice"):
        mod.subjects_from_lists('s1,s1', '')


def test_subjects_file(tmp_path):
    mod = load_launch_file(SUBJECTS_LAUNCH)
    (tmp_path / 'b.yaml').write_text('name: b\n')
    path = tmp_path / 'subjects.yaml'
    path.write_text('subjects:\n  s1: {model: fourbar.yaml}\n  s2: {model: b.yaml, method: kc}\n'
                    '  s3:\n')
    # a model beside the subjects file is taken from there, other names go to the node as they are
    assert mod.subjects_from_file(path) == {'s1': {'model': 'fourbar.yaml'},
                                            's2': {'model': str(tmp_path / 'b.yaml'),
                                                   'method': 'kc'}, 's3': {}}
    path.write_text('subjects:\n  s1: {modle: a.yaml}\n')
    with pytest.raises(ParamError, match=r"subjects.yaml: subjects: s1: unknown argument 'modle'"):
        mod.subjects_from_file(path)
    path.write_text('- s1\n- s2\n')
    with pytest.raises(ParamError, match=r'subjects.yaml: a subjects file is a mapping'):
        mod.subjects_from_file(path)


def test_subject_actions_refuse_bad_input():
    mod = load_launch_file(SUBJECTS_LAUNCH)
    values = {name: default for name, default, _ in mod.ARGUMENTS}
    with pytest.raises(ParamError, match='no subject given'):
        mod.subject_actions(values)
    with pytest.raises(ParamError, match=r"'1st' is not a valid namespace"):
        mod.subject_actions(dict(values, subjects='s1,1st'))
    with pytest.raises(ParamError, match='give one of them, not both'):
        mod.subject_actions(dict(values, subjects='s1', subjects_file='x.yaml'))
    assert len(mod.subject_actions(dict(values, subjects='s1,s2'))) == 2


def test_missing_params_file_is_refused(tmp_path):
    """launch_ros would start the node without a parameters file that is not there."""
    mod = load_launch_file(NODE_LAUNCH)
    values = {name: default for name, default, _ in mod.ARGUMENTS}
    with pytest.raises(ParamError, match=r"params_file: '.*nope.yaml' does not exist"):
        mod.kc_node(dict(values, params_file=str(tmp_path / 'nope.yaml')))
    with pytest.raises(ParamError, match=r'params_file: .* is not a file'):
        mod.kc_node(dict(values, params_file=str(tmp_path)))
