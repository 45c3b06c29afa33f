"""
Tests of kc_ros.io.layout: the CDR encoder and the rclpy builders write one layout.

The bag tool writes its outputs with `kc_ros.io.cdr.FrameEncoder`, the node with the
builders of `kc_ros.ros.conversions`; the bytes of the first decode to exactly the
messages of the second, on a planar and a spatial model.
"""

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointField
from std_msgs.msg import Header

from kc_ros import config_path, load_model
from kc_ros.core import estimates
from kc_ros.io import layout
from kc_ros.io.cdr import CdrCloud, cloud_from_cdr, FrameEncoder
from kc_ros.ros.conversions import (cloud_from_points, joint_state_from_estimate, stamp_from_ns,
                                    trajectory_from_estimate)

# lark (under rosidl type support) imports the deprecated sre_parse/sre_constants
pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

MODELS = ['fourbar.yaml', 'gait2392_lower_calibrated.yaml']   # planar, spatial
FRAME_IDS = ['', 'w', 'wo', 'wor', 'world', 'mocap_lab7', 'ü-frame']


@pytest.fixture(scope='module', params=MODELS)
def model(request):
    return load_model(config_path(request.param))


def frames(model, seed=3):
    """(stamp ns, frame id, points, status, estimate) cases, with NaN and without."""
    rng = np.random.default_rng(seed)
    for k, frame_id in enumerate(FRAME_IDS):
        points = rng.normal(size=(model.n_points, 3))
        if model.dimension == 2:
            points[:, 2] = 0.0
        if k % 2:
            points[k % model.n_points] = np.nan
        status = rng.integers(0, len(layout.STATUS_CODES), model.n_points).astype(np.int8)
        est = SimpleNamespace(**{name: rng.normal(size=model.n_coords)
                                 for name in ('q', 'qd', 'qdd')})
        yield int(rng.integers(-2**31, 2**31) * 10**9 + k), frame_id, points, status, est


def check(data, want):
    """
    The CDR bytes decode to exactly the rclpy message.

    Not compared as bytes: rclpy leaves its alignment padding uninitialised and pads the
    end of some messages, which the encoder does not.
    """
    assert deserialize_message(data, type(want)) == want


def test_clouds_with_and_without_status(model):
    enc = FrameEncoder(model)
    for ns, frame_id, points, status, _ in frames(model):
        header = Header(stamp=stamp_from_ns(ns), frame_id=frame_id)
        head = enc.header(ns, frame_id)
        plain = cloud_from_points(points, header)
        check(enc.cloud(head, points), plain)
        marked = cloud_from_points(points, header, status=status)
        check(enc.status_cloud(head, points, status), marked)
        assert plain.is_dense == marked.is_dense == bool(np.isfinite(points).all())
        assert (plain.point_step, marked.point_step) == (24, 32)
        assert marked.fields[-1].name == layout.STATUS_FIELD
        raw = np.frombuffer(bytes(marked.data), np.uint8).reshape(model.n_points, 32)
        np.testing.assert_array_equal(raw[:, 24], status)
        assert not raw[:, 25:].any()


def test_trajectories_and_joint_states(model):
    enc = FrameEncoder(model)
    for ns, frame_id, _, _, est in frames(model, seed=4):
        header = Header(stamp=stamp_from_ns(ns), frame_id=frame_id)
        head = enc.header(ns, frame_id)
        traj = trajectory_from_estimate(est, model, header)
        check(enc.trajectory(head, est.q, est.qd, est.qdd), traj)
        assert tuple(traj.joint_names) == layout.trajectory_names(model)
        state = joint_state_from_estimate(est, model, header)
        check(enc.joint_state(head, est.q, est.qd), state)
        names, index = layout.joint_state_selection(model)
        assert tuple(state.name) == names == tuple(model.angle_names)
        assert list(state.position) == est.q[index].tolist()


def test_encoder_refuses_the_wrong_point_count(model):
    enc = FrameEncoder(model)
    head = enc.header(0, 'world')
    with pytest.raises(ValueError, match=f'must have {model.n_points} rows'):
        enc.cloud(head, np.zeros((model.n_points + 1, 3)))
    with pytest.raises(ValueError, match=f'must have {model.n_points} rows'):
        enc.status_cloud(head, np.zeros((model.n_points - 1, 3)), [0])


def test_the_cloud_reader_reads_the_encoder():
    model = load_model(config_path('fourbar.yaml'))
    enc = FrameEncoder(model)
    points = np.arange(6.0).reshape(2, 3)
    cloud = cloud_from_cdr(enc.status_cloud(enc.header(1_500_000_000, 'lab'), points, [0, 4]))
    assert isinstance(cloud, CdrCloud)
    assert (cloud.sec, cloud.nanosec, cloud.frame_id) == (1, 500_000_000, 'lab')
    assert cloud.fields == layout.cloud_layout(status=True).fields
    assert (cloud.point_step, cloud.row_step) == (32, 64)


# -- the layout itself ---------------------------------------------------------------------
def test_datatype_codes_are_those_of_point_field():
    for code, name in layout.DATATYPE_NAMES.items():
        assert getattr(PointField, name) == code
        assert getattr(layout, name) == code
    assert set(layout.FLOAT_TYPES) == {PointField.FLOAT32, PointField.FLOAT64}


@pytest.mark.parametrize('dtype, size', [(np.float64, 8), (np.float32, 4)])
def test_cloud_layouts(dtype, size):
    code = PointField.FLOAT64 if size == 8 else PointField.FLOAT32
    plain = layout.cloud_layout(dtype)
    assert plain.fields == tuple(layout.Field(n, i * size, code, 1)
                                 for i, n in enumerate('xyz'))
    assert (plain.point_step, plain.row_step(5), plain.status) == (3 * size, 15 * size, False)
    marked = layout.cloud_layout(dtype, status=True)
    assert marked.fields[:3] == plain.fields
    assert marked.fields[3] == ('status', 3 * size, PointField.UINT8, 1)
    assert marked.point_step == 4 * size
    assert layout.cloud_layout(np.dtype(dtype), True) is marked
    data, dense = plain.data(np.array([[1.0, 2.0, np.inf]]))
    assert len(data) == 3 * size and not dense
    data, dense = marked.data(np.ones((2, 3)), [1, 2])
    assert len(data) == 8 * size and dense


def test_cloud_layout_refuses_other_types():
    with pytest.raises(ValueError, match='float32 or float64, got int32'):
        layout.cloud_layout(np.int32)


def test_status_codes_are_the_cores():
    assert dict(layout.STATUS_CODES) == {
        'measured': estimates.MEASURED, 'reconstructed': estimates.RECONSTRUCTED,
        'solved': estimates.SOLVED, 'unrecoverable': estimates.UNRECOVERABLE,
        'downweighted': estimates.DOWNWEIGHTED}
    assert max(layout.STATUS_CODES.values()) < 256   # one UINT8


def test_stamps_and_topics():
    assert layout.NS_PER_S == 10**9
    assert layout.stamp_parts(-1) == (-1, 999_999_999)
    assert layout.stamp_parts(2 * 10**9 + 5) == (2, 5)
    assert layout.absolute_topic('markers') == '/markers'
    assert layout.absolute_topic('/a/b') == '/a/b'


def test_one_definition_of_the_shared_names():
    from kc_ros.bag import common
    from kc_ros.ros import conversions, live
    assert common.absolute_topic is live.absolute_topic is layout.absolute_topic
    assert conversions.NS_PER_S is live.NS_PER_S is layout.NS_PER_S


def test_the_encoder_imports_no_message_package():
    code = ('import sys; import kc_ros.io.cdr, kc_ros.io.layout; '
            "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('rclpy', 'rosidl_runtime_py', 'rpyutils') or '.msg' in m or m.endswith('_msgs')"
            " or m.split('.')[0].endswith('_interfaces'))))")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == []
