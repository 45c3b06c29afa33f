"""
``kc_bag process`` on a bag of mocap4r2_msgs/Markers, and on clouds named by
``input.marker_names``: the topic's type decides the conversion.

Oracle: `process` of the same frames as model-ordered PointCloud2 messages (every output
message equal, 1e-9), written with the project's BagWriter.
"""

from pathlib import Path
import sys

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from kc_ros.bag.process import process
from kc_ros.core.errors import BagError
from kc_ros.core.params import load_params
from kc_ros.io.bagio import BagReader, BagWriter
from kc_ros.ros.conversions import (cloud_from_points, estimate_arrays_from_trajectory,
                                    stamp_from_ns)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'ros'))
from test_inputs import driver_stream, Markers, needs_mocap4r2  # noqa: E402

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

PARAMS = Path(__file__).resolve().parents[2] / 'config' / 'kc_node.yaml'
START = 1_700_000_000 * 10**9


@pytest.fixture(scope='module')
def trial():
    from kc_ros.studies.benchmark import make_fourbar_trial
    _, xy = make_fourbar_trial('gaussian', seed=5, duration=0.8)
    return np.concatenate([xy, np.zeros(xy.shape[:2] + (1,))], axis=2)


def write(path, kind, msgs):
    with BagWriter(path) as bag:
        bag.add_topic('/markers', kind)
        for msg in msgs:
            ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            bag.write('/markers', msg, ns)
    return path


def clouds(arrays, names=None, extra=None):
    """Model-ordered clouds of `arrays` (NaN: missing), or named: (names, extra points)."""
    out = []
    for k, frame in enumerate(arrays):
        points = frame if names is None else np.array(
            [frame[('P1', 'P2').index(n)] if n in ('P1', 'P2') else extra[k] for n in names])
        out.append(cloud_from_points(points, Header(stamp=stamp_from_ns(START + k * 10**7),
                                                    frame_id='mocap')))
    return out


def outputs(path):
    """Stamp ns -> (q, qd, qdd, consistent points) of an output bag."""
    got = {}
    for topic, msg, _, _ in BagReader(path).messages(['/consistent/coordinates',
                                                      '/consistent/markers']):
        key = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        entry = got.setdefault(key, {})
        if topic == '/consistent/coordinates':
            entry['q'] = np.concatenate(estimate_arrays_from_trajectory(msg)[1:])
        else:
            raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(-1, 32)
            entry['points'] = raw[:, :24].copy().view('<f8')
    return got


def assert_same(a, b):
    assert sorted(a) == sorted(b) and len(a) > 50
    for key in a:
        for name in ('q', 'points'):
            np.testing.assert_allclose(a[key][name], b[key][name], rtol=0, atol=1e-9)


@needs_mocap4r2
def test_a_bag_of_mocap4r2_markers_equals_the_pointcloud_run(tmp_path, trial):
    msgs, arrays = driver_stream(trial, START)
    assert sum(np.isnan(a).any() for a in arrays) > 5
    params = load_params(PARAMS)
    ref = process(write(tmp_path / 'cloud.mcap', PointCloud2, clouds(arrays)),
                  tmp_path / 'cloud_out.mcap', params=params)
    got = process(write(tmp_path / 'mocap.mcap', Markers, msgs), tmp_path / 'mocap_out.mcap',
                  params=params)
    assert got.frames_in == ref.frames_in == len(arrays) and got.dropped == ref.dropped
    assert_same(outputs(tmp_path / 'mocap_out.mcap'), outputs(tmp_path / 'cloud_out.mcap'))
    # the driver's marker that is not in the model is reported, not silently dropped
    last = [m for _, m, _, _ in BagReader(tmp_path / 'mocap_out.mcap').messages(
        ['/diagnostics'])][-1]
    values = {kv.key: kv.value for kv in last.status[0].values}
    assert values['input.unknown_markers'] == str(len(msgs))
    assert values['input.unknown_names'] == f'LKNE_extra ({len(msgs)})'
    ref_last = [m for _, m, _, _ in BagReader(tmp_path / 'cloud_out.mcap').messages(
        ['/diagnostics'])][-1]
    assert 'input.unknown_markers' not in {kv.key for kv in ref_last.status[0].values}


def test_named_clouds_in_a_bag_equal_the_model_ordered_run(tmp_path, trial):
    rng = np.random.default_rng(8)
    names = ['X9', 'P2', 'T0', 'P1']                  # shuffled, with extras
    extra = rng.uniform(-2, 2, (len(trial), 3))
    plain, kind = clouds(trial), PointCloud2
    ref = process(write(tmp_path / 'a.mcap', kind, plain), tmp_path / 'a_out.mcap',
                  params=load_params(PARAMS))
    named = load_params(PARAMS, {'input.marker_names': names})
    got = process(write(tmp_path / 'b.mcap', kind, clouds(trial, names, extra)),
                  tmp_path / 'b_out.mcap', params=named)
    assert got.frames_in == ref.frames_in and not got.dropped
    assert_same(outputs(tmp_path / 'b_out.mcap'), outputs(tmp_path / 'a_out.mcap'))
    # the same clouds without the names: the point count is refused, frame by frame
    bad = process(tmp_path / 'b.mcap', tmp_path / 'c_out.mcap', params=load_params(PARAMS))
    assert bad.dropped.get('point_count') == len(trial) and bad.frames_out == 0


def test_another_input_type_is_refused_with_both_names(tmp_path):
    from sensor_msgs.msg import JointState
    path = tmp_path / 'j.mcap'
    with BagWriter(path) as bag:
        bag.add_topic('/markers', JointState)
        bag.write('/markers', JointState(), START)
    with pytest.raises(BagError, match='not sensor_msgs/msg/PointCloud2 or '
                                       'mocap4r2_msgs/msg/Markers'):
        process(path, tmp_path / 'out.mcap')
