"""Tests of kc_ros.ros.conversions: messages <-> numpy, without rclpy.init."""

import time
from types import SimpleNamespace

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from kc_ros.core.errors import FrameError, KcError
from kc_ros.ros.conversions import (cloud_from_points, CloudFormatError, diagnostics_from_stats,
                                    estimate_arrays_from_trajectory, joint_state_from_estimate,
                                    markers_from_cloud, stamp_from_ns, stamp_from_sec, stamp_to_ns,
                                    stamp_to_sec, trajectory_from_estimate)

# lark (under rosidl type support) imports the deprecated sre_parse/sre_constants
pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

F32, F64 = PointField.FLOAT32, PointField.FLOAT64


def make_header(ns=1_700_000_000_123_456_789, frame='world'):
    return Header(stamp=stamp_from_ns(ns), frame_id=frame)


def raw_cloud(arrays, layout, point_step, width, height=1, row_step=None, bigendian=False):
    """
    Build a PointCloud2 byte by byte: an independent oracle of the layout.

    ``layout`` lists (name, offset, datatype); ``arrays`` maps name -> values
    (height * width,).

    """
    row_step = width * point_step if row_step is None else row_step
    data = bytearray(row_step * height)
    for name, offset, datatype in layout:
        fmt = ('>' if bigendian else '<') + ('f4' if datatype == F32 else 'f8')
        for k, value in enumerate(arrays[name]):
            row, col = divmod(k, width)
            start = row * row_step + col * point_step + offset
            raw = np.array(value, dtype=fmt).tobytes()
            data[start:start + len(raw)] = raw
    fields = [PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in layout]
    return PointCloud2(header=make_header(), height=height, width=width, fields=fields,
                       is_bigendian=bigendian, point_step=point_step, row_step=row_step,
                       data=bytes(data), is_dense=True)


def xyz(points):
    return {'x': points[:, 0], 'y': points[:, 1], 'z': points[:, 2]}


@pytest.fixture
def points():
    return np.random.default_rng(1).normal(size=(7, 3))


# ---------------------------------------------------------------- markers_from_cloud

@pytest.mark.parametrize('dtype', [np.float64, np.float32])
def test_cloud_round_trip(points, dtype):
    msg = cloud_from_points(points, make_header(), dtype=dtype)
    out = markers_from_cloud(msg, 7)
    assert out.dtype == np.float64 and out.shape == (7, 3)
    np.testing.assert_array_equal(out, points.astype(dtype).astype(np.float64))


@pytest.mark.parametrize('dtype', [np.float64, np.float32])
def test_cloud_round_trip_through_cdr(points, dtype):
    msg = deserialize_message(serialize_message(cloud_from_points(points, make_header(),
                                                                  dtype=dtype)), PointCloud2)
    np.testing.assert_array_equal(markers_from_cloud(msg, 7),
                                  points.astype(dtype).astype(np.float64))


def test_padded_point_step_with_intensity(points):
    layout = [('x', 0, F32), ('y', 4, F32), ('z', 8, F32), ('intensity', 16, F32)]
    arrays = dict(xyz(points), intensity=np.arange(7.0))
    msg = raw_cloud(arrays, layout, point_step=32, width=7)
    np.testing.assert_array_equal(markers_from_cloud(msg, 7),
                                  points.astype(np.float32).astype(np.float64))


def test_fields_in_odd_order_offsets_and_mixed_types(points):
    layout = [('rgb', 0, F32), ('z', 4, F64), ('y', 13, F32), ('x', 20, F64)]
    arrays = dict(xyz(points), rgb=np.zeros(7))
    msg = raw_cloud(arrays, layout, point_step=29, width=7)
    expected = points.copy()
    expected[:, 1] = expected[:, 1].astype(np.float32)
    np.testing.assert_array_equal(markers_from_cloud(msg, 7), expected)


def test_organized_cloud_with_row_padding():
    pts = np.random.default_rng(2).normal(size=(6, 3))
    layout = [('x', 0, F64), ('y', 8, F64), ('z', 16, F64)]
    msg = raw_cloud(xyz(pts), layout, point_step=24, width=3, height=2, row_step=3 * 24 + 16)
    np.testing.assert_array_equal(markers_from_cloud(msg, 6), pts)


def test_occlusion_nan_zero_and_inf(points):
    pts = points.copy()
    pts[1] = 0.0                 # all three exactly 0: occluded
    pts[2, 1] = np.nan           # one NaN: the whole marker missing
    pts[3, 2] = np.inf
    pts[4] = [0.0, 0.0, 1e-300]  # not all zero: kept
    pts[5] = [0.0, 2.0, 0.0]
    out = markers_from_cloud(cloud_from_points(pts, make_header()), 7)
    assert np.isnan(out[1:4]).all()
    np.testing.assert_array_equal(out[[0, 4, 5, 6]], pts[[0, 4, 5, 6]])


@pytest.mark.parametrize('dtype', [np.float64, np.float32])
def test_big_cloud(dtype):
    pts = np.random.default_rng(3).uniform(-2, 2, size=(100_000, 3))
    pts[::97] = np.nan
    out = markers_from_cloud(cloud_from_points(pts, make_header(), dtype=dtype), len(pts))
    np.testing.assert_array_equal(out, pts.astype(dtype).astype(np.float64))


def test_parse_is_fast():
    msg = cloud_from_points(np.random.default_rng(4).normal(size=(40, 3)), make_header())
    markers_from_cloud(msg, 40)
    n = 2000
    start = time.perf_counter()
    for _ in range(n):
        markers_from_cloud(msg, 40)
    per_call = (time.perf_counter() - start) / n
    assert per_call < 200e-6, f'{per_call * 1e6:.1f} us per 40-marker cloud'


def xyz_cloud(**changes):
    msg = cloud_from_points(np.ones((4, 3)), make_header())
    for key, value in changes.items():
        setattr(msg, key, value)
    return msg


@pytest.mark.parametrize('msg, n, reason, match', [
    (xyz_cloud(), 5, 'point_count', r'4 points \(4 x 1\), the model has 5 markers'),
    (xyz_cloud(height=2, width=2), 5, 'point_count', r'4 points \(2 x 2\)'),
    (xyz_cloud(fields=[PointField(name='x', offset=0, datatype=F64, count=1),
                       PointField(name='y', offset=8, datatype=F64, count=1)]),
     4, 'fields', r"lacks field\(s\) \['z'\]; it has \['x', 'y'\]"),
    (xyz_cloud(fields=[PointField(name=n, offset=0, datatype=F64, count=1)
                       for n in 'xyzx']), 4, 'fields', "field 'x' twice"),
    (xyz_cloud(fields=[PointField(name=n, offset=8 * i, datatype=F64, count=2 if i else 1)
                       for i, n in enumerate('xyz')]), 4, 'fields', "'y' has count 2"),
    (xyz_cloud(fields=[PointField(name=n, offset=4 * i,
                                  datatype=PointField.INT32 if n == 'z' else F32, count=1)
                       for i, n in enumerate('xyz')]),
     4, 'datatype', r"'z' has unsupported datatype 5 \(INT32\)"),
    (xyz_cloud(is_bigendian=True), 4, 'endianness', 'big-endian'),
    (xyz_cloud(data=bytes(95)), 4, 'truncated', 'has 95 bytes, its layout needs 96'),
    (xyz_cloud(point_step=20), 4, 'layout', "'z' at offset 16 does not fit in point_step 20"),
    (xyz_cloud(height=2, width=2, row_step=40), 4, 'layout', 'row_step 40 is less than'),
])
def test_frame_errors(msg, n, reason, match):
    with pytest.raises(FrameError, match=match) as info:
        markers_from_cloud(msg, n)
    assert isinstance(info.value, CloudFormatError) and isinstance(info.value, KcError)
    assert info.value.reason == reason


def test_data_as_plain_list(points):
    msg = cloud_from_points(points, make_header())
    msg.data = list(bytes(msg.data))
    np.testing.assert_array_equal(markers_from_cloud(msg, 7), points)


# ---------------------------------------------------------------- cloud_from_points

@pytest.mark.parametrize('dtype, size, datatype', [(np.float64, 8, F64), (np.float32, 4, F32)])
def test_cloud_layout(points, dtype, size, datatype):
    header = make_header(frame='mocap')
    msg = cloud_from_points(points, header, dtype=dtype)
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 7, 3 * size,
                                                                     21 * size)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ('x', 0, datatype, 1), ('y', size, datatype, 1), ('z', 2 * size, datatype, 1)]
    assert not msg.is_bigendian and msg.is_dense
    assert msg.header.frame_id == 'mocap' and stamp_to_ns(msg.header.stamp) == stamp_to_ns(
        header.stamp)
    np.testing.assert_array_equal(
        np.frombuffer(bytes(msg.data), dtype=np.dtype(dtype).newbyteorder('<')).reshape(7, 3),
        points.astype(dtype))


def test_cloud_is_dense_false_with_nan(points):
    points[3, 0] = np.nan
    assert not cloud_from_points(points, make_header()).is_dense


def test_cloud_bad_input():
    with pytest.raises(ValueError, match=r'shape \(n, 3\), got \(4, 2\)'):
        cloud_from_points(np.zeros((4, 2)), make_header())
    with pytest.raises(ValueError, match='float32 or float64'):
        cloud_from_points(np.zeros((4, 3)), make_header(), dtype=np.int32)


# ---------------------------------------------------------------- trajectory, joint state

@pytest.fixture
def model():
    return SimpleNamespace(
        dimension=2, marker_names=('P1', 'P2'), point_names=('P1', 'P2'),
        coordinate_names=('P1.x', 'P1.y', 'P2.x', 'P2.y', 'crank', 'rocker'),
        angle_names=('crank', 'rocker'), n_markers=2, n_points=2,
        angle_index=np.array([4, 5]))


@pytest.fixture
def estimate():
    rng = np.random.default_rng(5)
    return SimpleNamespace(t=0.25, q=rng.normal(size=6), qd=rng.normal(size=6),
                           qdd=rng.normal(size=6))


def test_trajectory_from_estimate(estimate, model):
    msg = trajectory_from_estimate(estimate, model, make_header(frame='lab'))
    assert list(msg.joint_names) == list(model.coordinate_names)
    assert msg.header.frame_id == 'lab'
    assert len(msg.points) == 1
    point = msg.points[0]
    assert list(point.positions) == estimate.q.tolist()
    assert list(point.velocities) == estimate.qd.tolist()
    assert list(point.accelerations) == estimate.qdd.tolist()
    assert (point.time_from_start.sec, point.time_from_start.nanosec) == (0, 0)
    names, q, qd, qdd = estimate_arrays_from_trajectory(
        deserialize_message(serialize_message(msg), type(msg)))
    assert names == model.coordinate_names
    for got, want in ((q, estimate.q), (qd, estimate.qd), (qdd, estimate.qdd)):
        np.testing.assert_array_equal(got, want)


def test_trajectory_errors(estimate, model):
    short = SimpleNamespace(q=estimate.q[:5], qd=estimate.qd, qdd=estimate.qdd)
    with pytest.raises(ValueError, match='estimate q has 5 values, the model has 6'):
        trajectory_from_estimate(short, model, make_header())
    msg = trajectory_from_estimate(estimate, model, make_header())
    msg.points[0].velocities = []
    names, q, qd, qdd = estimate_arrays_from_trajectory(msg)
    assert np.isnan(qd).all() and qd.shape == (6,)
    msg.points[0].accelerations = [1.0, 2.0]
    with pytest.raises(FrameError, match='6 joint names but 2 accelerations'):
        estimate_arrays_from_trajectory(msg)
    msg.points = []
    with pytest.raises(FrameError, match='no point'):
        estimate_arrays_from_trajectory(msg)


def test_joint_state_from_estimate(estimate, model):
    msg = joint_state_from_estimate(estimate, model, make_header(frame='lab'))
    assert list(msg.name) == ['crank', 'rocker']
    assert list(msg.position) == estimate.q[4:].tolist()
    assert list(msg.velocity) == estimate.qd[4:].tolist()
    assert list(msg.effort) == []
    assert msg.header.frame_id == 'lab'


# ---------------------------------------------------------------- diagnostics

def test_diagnostics_from_stats():
    stamp = stamp_from_ns(12_000_000_001)
    stats = {'level': 'WARN', 'message': '3 frames rejected', 'frames_in': 100,
             'residual_max': 1.5e-11, 'rejected_point_count': 3}
    msg = diagnostics_from_stats(stats, stamp, 'kc_node', 'subject_1')
    assert stamp_to_ns(msg.header.stamp) == 12_000_000_001
    (status,) = msg.status
    assert status.name == 'kc_node: kinematic consistency'
    assert status.level == DiagnosticStatus.WARN
    assert status.message == '3 frames rejected' and status.hardware_id == 'subject_1'
    assert [(kv.key, kv.value) for kv in status.values] == [
        ('frames_in', '100'), ('residual_max', '1.5e-11'), ('rejected_point_count', '3')]


@pytest.mark.parametrize('level, byte', [
    ('OK', b'\x00'), ('warn', b'\x01'), ('ERROR', b'\x02'), ('STALE', b'\x03'), (2, b'\x02'),
    (b'\x01', b'\x01'), (None, b'\x00')])
def test_diagnostic_levels(level, byte):
    stats = {} if level is None else {'level': level}
    status = diagnostics_from_stats(stats, Time(), 'n', 'h').status[0]
    assert status.level == byte and status.message == '' and list(status.values) == []


def test_diagnostic_bad_level():
    with pytest.raises(ValueError, match="level must be .* got 'BAD'"):
        diagnostics_from_stats({'level': 'BAD'}, Time(), 'n', 'h')


# ---------------------------------------------------------------- stamps

@pytest.mark.parametrize('ns', [0, 1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789,
                                (2**31 - 1) * 10**9 + 999_999_999, -1, -1_700_000_000,
                                -2**31 * 10**9])
def test_stamps_exact(ns):
    stamp = stamp_from_ns(ns)
    assert 0 <= stamp.nanosec < 10**9
    assert stamp.sec * 10**9 + stamp.nanosec == ns
    assert stamp_to_ns(stamp) == ns
    if ns < 0:      # no capture time: refused (test/ros/test_cloud_fuzz.py)
        with pytest.raises(FrameError, match='not a capture time'):
            stamp_to_sec(stamp)
        return
    assert stamp_to_sec(stamp) == pytest.approx(ns / 1e9, rel=1e-15, abs=1e-9)


def test_stamp_values_and_range():
    stamp = stamp_from_ns(-1_700_000_000)
    assert (stamp.sec, stamp.nanosec) == (-2, 300_000_000)  # -1.7 s, the ROS convention
    assert stamp_to_sec(Time(sec=3, nanosec=250_000_000)) == 3.25
    assert stamp_to_ns(stamp_from_sec(1.5)) == 1_500_000_000
    assert stamp_to_ns(stamp_from_sec(0.1)) == 100_000_000
    with pytest.raises(ValueError, match='outside the range'):
        stamp_from_ns(2**31 * 10**9)


def test_cloud_with_status_field_round_trip():
    points = np.arange(12.0).reshape(4, 3) + 1.0
    msg = cloud_from_points(points, Header(frame_id='world'), status=[0, 1, 2, 3])
    assert [f.name for f in msg.fields] == ['x', 'y', 'z', 'status']
    assert msg.fields[3].datatype == PointField.UINT8 and msg.fields[3].offset == 24
    assert msg.point_step == 32 and msg.row_step == 128 and len(msg.data) == 128
    np.testing.assert_array_equal(markers_from_cloud(msg, 4), points)
    status = np.frombuffer(bytes(msg.data), np.uint8).reshape(4, 32)[:, 24]
    np.testing.assert_array_equal(status, [0, 1, 2, 3])
