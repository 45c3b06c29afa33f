"""
Tests of kc_ros.ros.inputs: each input type to the model-ordered marker array, and a live
``kc_node`` with ``input.type:=mocap4r2_markers`` against the offline pipeline.

Oracles: the model-ordered array the messages were made from (NaN where a marker was left
out or sent at (0, 0, 0)), and `Pipeline.step` on those arrays (to 1e-9). The live test runs
in a ROS_DOMAIN_ID of the block `test_node.new_domain` reserves.
"""

import numpy as np
import pytest
from std_msgs.msg import Header

from kc_ros import load_model, load_params, Pipeline
from kc_ros.core.errors import FrameError, ParamError
from kc_ros.core.params import validate
from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns, stamp_to_ns
from kc_ros.ros.inputs import load_mapping, MarkerInput

try:
    from mocap4r2_msgs.msg import Marker, Markers
except ImportError:   # optional: the tests that need it skip
    Marker = Markers = None

needs_mocap4r2 = pytest.mark.skipif(
    Markers is None, reason='mocap4r2_msgs is not importable (bash ../shared/ros2/setup.sh '
    '.venv builds it)')
pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

MODEL_NAMES = ('P1', 'P2')


class FakeModel:
    """What the conversion reads of a model: its marker names, in order."""

    def __init__(self, names):
        self.marker_names, self.n_markers = tuple(names), len(names)


def params(**values):
    return load_params(None, {f'input.{k}': v for k, v in values.items()})


def frames(n=60, seed=4):
    """Model-ordered markers (n, 5, 3) of a 5-marker model, none at the origin."""
    rng = np.random.default_rng(seed)
    return rng.uniform(0.5, 2.0, (n, 5, 3)) * rng.choice([-1, 1], (n, 5, 3))


def markers_msg(points, names, ns, indices=None):
    """A mocap4r2_msgs/Markers of `points` (k, 3) named `names` ('' for an unnamed one)."""
    msg = Markers(header=Header(stamp=stamp_from_ns(ns), frame_id='mocap'), frame_number=ns)
    for k, (p, name) in enumerate(zip(points, names)):
        m = Marker(marker_name=name, marker_index=k if indices is None else indices[k])
        m.translation.x, m.translation.y, m.translation.z = (float(v) for v in p)
        msg.markers.append(m)
    return msg


# -- pointcloud with input.marker_names ----------------------------------------------------
def test_named_cloud_points_go_to_their_model_markers():
    model = FakeModel(['A', 'B', 'C', 'D', 'E'])
    listed = ['X1', 'D', 'A', 'E', 'X2', 'B']          # shuffled, C absent, two extras
    conv = MarkerInput(params(marker_names=listed))
    rng = np.random.default_rng(1)
    for truth in frames(10):
        cloud_points = np.array([truth['ABCDE'.index(n)] if n in 'ABCDE' else
                                 rng.uniform(-9, 9, 3) for n in listed])
        cloud = cloud_from_points(cloud_points, Header(frame_id='m'))
        got = conv.markers(cloud, model)
        want = truth.copy()
        want[2] = np.nan
        np.testing.assert_array_equal(got, want)


def test_a_named_cloud_of_another_size_is_a_point_count_frame_error():
    conv = MarkerInput(params(marker_names=['B', 'A', 'Z']))
    cloud = cloud_from_points(np.ones((2, 3)), Header(frame_id='m'))
    with pytest.raises(FrameError, match='3 markers') as info:
        conv.markers(cloud, FakeModel('AB'))
    assert info.value.reason == 'point_count'


def test_model_order_without_names_and_names_that_match_nothing():
    cloud = cloud_from_points(np.array([[1.0, 2, 3], [0, 0, 0]]), Header(frame_id='m'))
    got = MarkerInput(params()).markers(cloud, FakeModel('AB'))
    np.testing.assert_array_equal(got, [[1, 2, 3], [np.nan] * 3])
    with pytest.raises(ParamError, match='none of'):
        MarkerInput(params(marker_names=['X', 'Y'])).check(FakeModel('AB'))


@pytest.mark.parametrize('value', [['A', 'A'], ['A', ''], 'A', [1, 2]])
def test_marker_names_must_be_distinct_strings(value):
    with pytest.raises(ParamError, match='input.marker_names: must be a list of distinct'):
        validate({'input.marker_names': value})


# -- mocap4r2_msgs/Markers -----------------------------------------------------------------
@needs_mocap4r2
def test_markers_by_name_occluded_absent_unknown_and_repeated():
    model = FakeModel('ABCDE')
    conv = MarkerInput(params(type='mocap4r2_markers'))
    truth = frames(1)[0]
    # E absent, B at (0, 0, 0), D given twice, an unknown one; shuffled
    names = ['D', 'zz', 'C', 'A', 'B', 'D']
    points = [truth[3], [5.0, 5, 5], truth[2], truth[0], [0.0, 0, 0], truth[3] + 1]
    got = conv.markers(markers_msg(points, names, 1), model)
    want = truth.copy()
    want[[1, 3, 4]] = np.nan
    np.testing.assert_array_equal(got, want)
    assert conv.unknown == {'zz': 1} and conv.unknown_total == 1


@needs_mocap4r2
def test_markers_by_index_through_the_mapping_file(tmp_path):
    path = tmp_path / 'ids.yaml'
    path.write_text("'7': B\n'3': A\n")
    conv = MarkerInput(load_params(None, {'input.type': 'mocap4r2_markers',
                                          'input.mapping_file': str(path)}))
    msg = markers_msg([[1.0, 2, 3], [4.0, 5, 6], [7.0, 8, 9]], ['', '', 'A'],
                      1, indices=[7, 9, 0])
    got = conv.markers(msg, FakeModel('AB'))
    np.testing.assert_array_equal(got, [[7, 8, 9], [1, 2, 3]])
    assert conv.unknown == {'#9': 1}


@pytest.mark.parametrize('text, match', [
    ('[A, B]', 'non-empty mapping'), ("'0': A\n'1': A\n", 'several indices'),
    ('x: A\n', 'integer marker index'), ("'0': ''\n", 'non-empty marker name')])
def test_bad_mapping_files_are_refused(tmp_path, text, match):
    path = tmp_path / 'm.yaml'
    path.write_text(text)
    with pytest.raises(ParamError, match=match):
        load_mapping(path)


def test_without_mocap4r2_msgs_the_error_says_how_to_install(monkeypatch):
    import kc_ros.ros.inputs as inputs

    def missing(name):
        raise ImportError('No module named mocap4r2_msgs')
    monkeypatch.setattr(inputs, 'message_class', missing)
    with pytest.raises(ParamError, match=r'setup\.sh VENV.*mocap4r2_msgs package') as info:
        MarkerInput(params(type='mocap4r2_markers'))
    assert '\n' not in str(info.value)


# -- live: kc_node with input.type:=mocap4r2_markers ---------------------------------------
def driver_stream(trial, start_ns, seed=3):
    """
    Markers messages of a trial (n, 2, 3) as a driver sends them, and the model-ordered
    arrays they stand for: shuffled, one marker absent or at (0, 0, 0) now and then, an
    unknown marker in every message.
    """
    rng = np.random.default_rng(seed)
    msgs, arrays = [], []
    for k, frame in enumerate(trial):
        want = frame.copy()
        names, points = list(MODEL_NAMES), [p for p in frame]
        if k % 7 == 3:
            gone = rng.integers(2)
            want[gone] = np.nan
            if k % 2:
                points[gone] = np.zeros(3)
            else:
                del names[gone], points[gone]
        names.append('LKNE_extra')
        points.append(rng.uniform(-1, 1, 3))
        order = rng.permutation(len(names))
        msgs.append(markers_msg([points[i] for i in order], [names[i] for i in order],
                                start_ns + k * 10_000_000))
        arrays.append(want)
    return msgs, arrays


@needs_mocap4r2
def test_live_node_reads_mocap4r2_markers_as_the_pipeline(tmp_path):
    from rclpy.qos import QoSProfile
    from test_node import Graph, new_domain, NodeProcess, PARAMS_FILE, send_and_compare
    from test_node import stream_start
    from kc_ros.ros.conversions import stamp_to_sec
    from kc_ros.studies.benchmark import make_fourbar_trial
    _, xy = make_fourbar_trial('gaussian')
    trial = np.concatenate([xy, np.zeros(xy.shape[:2] + (1,))], axis=2)[:80]
    msgs, arrays = driver_stream(trial, stream_start(len(trial)))
    p = load_params(PARAMS_FILE)
    pipe, expected = Pipeline(load_model(p.model_path()), p), {}
    for msg, arr in zip(msgs, arrays):
        try:
            expected[stamp_to_ns(msg.header.stamp)] = pipe.step(
                stamp_to_sec(msg.header.stamp), arr)
        except FrameError:
            pass
    assert len(expected) > 60
    domain = new_domain()
    proc = NodeProcess(tmp_path, domain, '-p', 'input.type:=mocap4r2_markers')
    graph = Graph(domain, markers_topic='/unused', proc=proc)
    try:
        graph.pub = graph.node.create_publisher(Markers, '/markers', QoSProfile(depth=100))
        graph.connect()
        for key in send_and_compare(graph, msgs, expected):
            est = expected[key]
            cloud = graph.outputs['consistent/markers'][key][0]
            assert cloud.header.frame_id == 'mocap'
            raw = np.frombuffer(bytes(cloud.data), np.uint8).reshape(-1, 32)
            np.testing.assert_allclose(raw[:, :24].copy().view('<f8'), est.points,
                                       rtol=0, atol=1e-9)
        # the driver's marker that the model does not have, in /diagnostics
        diag = graph.diagnostics_after(0, lambda d: d.get('input.unknown_markers', 0)
                                       >= len(msgs), timeout=10.0)
        assert diag['input.unknown_names'] == f"LKNE_extra ({diag['input.unknown_markers']})"
    finally:
        graph.close()
        code, err = proc.stop()
    assert code == 0, err


def test_node_without_mocap4r2_msgs_stops_with_one_line(tmp_path):
    """A mocap4r2_msgs that cannot be imported (a planted stub that raises)."""
    import subprocess
    import sys
    from test_node import new_domain, PARAMS_FILE, ROOT
    stub = tmp_path / 'stub' / 'mocap4r2_msgs'
    stub.mkdir(parents=True)
    (stub / '__init__.py').write_text('raise ImportError("mocap4r2_msgs is not built")\n')
    (stub / 'msg.py').write_text('raise ImportError("mocap4r2_msgs is not built")\n')
    import os
    env = dict(os.environ, ROS_DOMAIN_ID=str(new_domain()),
               PYTHONPATH=os.pathsep.join([str(stub.parent), str(ROOT)]))
    out = subprocess.run([sys.executable, '-m', 'kc_ros.ros.node', '--ros-args',
                          '--params-file', str(PARAMS_FILE), '-p',
                          'input.type:=mocap4r2_markers'], env=env, capture_output=True,
                         text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.startswith('kc_node:')]
    assert len(lines) == 1 and 'setup.sh VENV' in lines[0], out.stderr
