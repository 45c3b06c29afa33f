"""
Input clouds and stamps as the node and ``kc_bag process`` read them, fuzzed.

Oracles: a slow reference reader of a PointCloud2 (one `struct.unpack_from` per value) for
what `markers_from_cloud` returns; rclpy's deserialization for what the fast CDR reader
`cloud_from_cdr` returns; and the rule that only a `FrameError` (a `KcError`) leaves the
conversions, so that a frame is dropped with its reason, never an internal error. The
property tests draw cloud layouts and bytes with hypothesis. No ROS graph: no DDS.
"""

import math
import struct

from builtin_interfaces.msg import Time
from hypothesis import assume, given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from kc_ros import load_model, load_params, Pipeline
from kc_ros.bag.process import _Run
from kc_ros.core.errors import FrameError
from kc_ros.core.params import config_path
from kc_ros.core.stream import Stream
from kc_ros.io.cdr import CdrCloud, cloud_from_cdr
from kc_ros.ros.conversions import (cloud_from_points, CloudFormatError, markers_from_cloud,
                                    stamp_to_sec)

# lark (under rosidl type support) imports the deprecated sre_parse/sre_constants
pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

FOURBAR = load_model(config_path('fourbar.yaml'))
N_MARKERS = FOURBAR.n_markers
FORMATS = {7: '<f', 8: '<d'}       # FLOAT32, FLOAT64
FUZZ = settings(max_examples=200, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


# -- stamps --------------------------------------------------------------------------------
@pytest.mark.parametrize('sec, nanosec', [(1, 4_000_000_000), (0, 1_000_000_000),
                                          (-1, 0), (-5, 999_999_999)])
def test_a_stamp_outside_the_ros_rule_is_refused_as_bad_stamp(sec, nanosec):
    with pytest.raises(FrameError, match=f'stamp sec {sec}, nanosec {nanosec} is not a '
                                         'capture time') as info:
        stamp_to_sec(Time(sec=sec, nanosec=nanosec))
    assert info.value.reason == 'bad_stamp'
    with pytest.raises(FrameError, match='bad|capture'):     # the CDR reader's record too
        stamp_to_sec(CdrCloud(sec, nanosec, 'lab', 1, 2, (), False, 24, 48, b''))


def test_stamps_inside_the_rule_are_converted():
    assert stamp_to_sec(Time(sec=0, nanosec=0)) == 0.0
    assert stamp_to_sec(Time(sec=3, nanosec=999_999_999)) == 3.999999999
    assert stamp_to_sec(Time(sec=2**31 - 1, nanosec=5)) == 2147483647.000000005


def test_the_node_conversion_drops_a_bad_stamp_and_goes_on():
    stream = Stream(Pipeline(FOURBAR, load_params(config_path('kc_node.yaml'))))

    def convert(m):     # the node's conversion (kc_ros.ros.node.KcNode._on_markers)
        return stamp_to_sec(m.header.stamp), markers_from_cloud(m, N_MARKERS)
    xyz = np.array([[2.0, 0.0, 0.0], [7.0, 4.0, 0.0]])
    good = cloud_from_points(xyz, Header(stamp=Time(sec=1, nanosec=0), frame_id='lab'))
    bad = cloud_from_points(xyz, Header(stamp=Time(sec=1, nanosec=4_000_000_000)))
    later = cloud_from_points(xyz, Header(stamp=Time(sec=1, nanosec=10_000_000)))
    assert len(stream.push_message(good, convert, 'good').outputs) == 1
    assert [d.reason for d in stream.push_message(bad, convert, 'bad').drops] == ['bad_stamp']
    assert len(stream.push_message(later, convert, 'later').outputs) == 1
    assert stream.dropped == {'bad_stamp': 1}


# -- clouds: layouts -----------------------------------------------------------------------
def reference_markers(msg, n_markers):
    """The markers of a cloud `markers_from_cloud` accepted, one unpack per value."""
    fields = {f.name: f for f in msg.fields}
    data = bytes(msg.data)
    out = np.empty((n_markers, 3))
    for i in range(n_markers):
        row, col = divmod(i, msg.width)
        base = row * msg.row_step + col * msg.point_step
        for j, name in enumerate('xyz'):
            f = fields[name]
            out[i, j] = struct.unpack_from(FORMATS[f.datatype], data, base + f.offset)[0]
    missing = ~(np.isfinite(out).all(axis=1) & (out != 0).any(axis=1))
    out[missing] = np.nan
    return out


BIG = st.sampled_from([2**31 - 1, 2**31, 2**32 - 1])


@st.composite
def clouds(draw):
    """A PointCloud2 whose layout is often valid, then maybe broken in one or more ways."""
    width, height = draw(st.sampled_from([(N_MARKERS, 1), (1, N_MARKERS)]))
    names = ['x', 'y', 'z']
    types = [draw(st.sampled_from([7, 8])) for _ in names]
    offsets, at = [], 0
    for dt in types:
        at += draw(st.integers(0, 5))
        offsets.append(at)
        at += 4 if dt == 7 else 8
    fields = [(n, o, dt, 1) for n, o, dt in zip(names, offsets, types)]
    if draw(st.booleans()):
        fields.append(('rgb', at, 7, 1))
        at += 4
    point_step = at + draw(st.integers(0, 8))
    row_step = width * point_step + draw(st.integers(0, 16))
    big = False
    for fault in draw(st.lists(st.sampled_from(
            ['shuffle', 'drop_field', 'dup_field', 'rename', 'datatype', 'count', 'offset',
             'point_step', 'row_step', 'width', 'height', 'bigendian', 'huge']), max_size=3)):
        if fault == 'shuffle':
            fields = draw(st.permutations(fields))
        elif fault == 'drop_field' and fields:
            fields.pop(draw(st.integers(0, len(fields) - 1)))
        elif fault == 'dup_field' and fields:
            fields.append(fields[draw(st.integers(0, len(fields) - 1))])
        elif fault == 'rename' and fields:
            k = draw(st.integers(0, len(fields) - 1))
            fields[k] = (draw(st.sampled_from(['X', 'x ', '', 'z', 'é'])),) + fields[k][1:]
        elif fault == 'datatype' and fields:
            k = draw(st.integers(0, len(fields) - 1))
            fields[k] = fields[k][:2] + (draw(st.integers(0, 255)), fields[k][3])
        elif fault == 'count' and fields:
            k = draw(st.integers(0, len(fields) - 1))
            fields[k] = fields[k][:3] + (draw(st.sampled_from([0, 2, 2**32 - 1])),)
        elif fault == 'offset' and fields:
            k = draw(st.integers(0, len(fields) - 1))
            fields[k] = (fields[k][0], draw(st.one_of(st.integers(0, 64), BIG))) + fields[k][2:]
        elif fault == 'point_step':
            point_step = draw(st.one_of(st.integers(0, 64), BIG))
        elif fault == 'row_step':
            row_step = draw(st.one_of(st.integers(0, 200), BIG))
        elif fault == 'width':
            width = draw(st.one_of(st.integers(0, 4), BIG))
        elif fault == 'height':
            height = draw(st.one_of(st.integers(0, 3), BIG))
        elif fault == 'huge':
            width, height = 2**32 - 1, 2**32 - 1
        else:
            big = True
    n_bytes = max(0, (min(height, 4) - 1) * min(row_step, 512) + min(width, 4)
                  * min(point_step, 128))
    n_bytes = draw(st.sampled_from([n_bytes, max(0, n_bytes - 1), n_bytes + 7, 0]))
    data = draw(st.binary(min_size=n_bytes, max_size=n_bytes))
    stamp = draw(st.one_of(st.tuples(st.integers(0, 2**31 - 1), st.integers(0, 10**9 - 1)),
                           st.tuples(st.integers(-2**31, 2**31 - 1), st.integers(0, 2**32 - 1))))
    msg = PointCloud2(header=Header(stamp=Time(sec=stamp[0], nanosec=stamp[1]),
                                    frame_id='lab'),
                      height=height, width=width, is_bigendian=big, point_step=point_step,
                      row_step=row_step, is_dense=False, data=data)
    msg.fields = [PointField(name=n, offset=o, datatype=dt, count=c) for n, o, dt, c in fields]
    return msg


@FUZZ
@given(clouds())
def test_any_cloud_layout_gives_the_reference_markers_or_a_cloud_format_error(msg):
    try:
        markers = markers_from_cloud(msg, N_MARKERS)
    except CloudFormatError as exc:     # a FrameError with one of the cloud reasons
        assert exc.reason in ('point_count', 'fields', 'datatype', 'endianness', 'layout',
                              'truncated')
        return
    assert markers.shape == (N_MARKERS, 3) and markers.dtype == np.float64
    np.testing.assert_array_equal(markers, reference_markers(msg, N_MARKERS))


def test_the_layouts_drawn_reach_every_outcome():
    """The strategy is not vacuous: draws of it are accepted and refused by each reason."""
    seen = set()

    @settings(max_examples=500, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(clouds())
    def collect(msg):
        try:
            markers_from_cloud(msg, N_MARKERS)
            seen.add('ok')
        except CloudFormatError as exc:
            seen.add(exc.reason)
    collect()
    assert seen >= {'ok', 'point_count', 'fields', 'datatype', 'endianness', 'layout',
                    'truncated'}


def test_a_point_step_beyond_numpy_is_a_layout_error():
    """It made numpy raise ValueError ('integer won't fit into a C int'): an internal error."""
    msg = cloud_from_points(np.ones((N_MARKERS, 3)), Header())
    msg.point_step = 2**31
    with pytest.raises(CloudFormatError, match='point_step 2147483648 is beyond') as info:
        markers_from_cloud(msg, N_MARKERS)
    assert info.value.reason == 'layout'


# -- clouds: bytes -------------------------------------------------------------------------
def _good_bytes():
    xyz = np.array([[2.0, 0.0, 0.0], [7.0, 4.0, 0.0]])
    return serialize_message(cloud_from_points(xyz, Header(stamp=Time(sec=3, nanosec=4),
                                                           frame_id='lab')))


GOOD = _good_bytes()


@st.composite
def cdr_bytes(draw):
    """Serialized clouds of random layouts, valid clouds with bytes changed, or noise."""
    kind = draw(st.sampled_from(['layout', 'mutated', 'noise', 'cut']))
    if kind == 'layout':
        return serialize_message(draw(clouds()))
    if kind == 'noise':
        return draw(st.binary(max_size=200))
    data = bytearray(GOOD)
    if kind == 'cut':
        return bytes(data[:draw(st.integers(0, len(data)))])
    for _ in range(draw(st.integers(1, 4))):
        at = draw(st.integers(0, len(data) - 1))
        if draw(st.booleans()):
            data[at] = draw(st.integers(0, 255))
        else:
            data[at:at + 4] = struct.pack('<I', draw(st.sampled_from(
                [0, 1, 7, 255, 2**31 - 1, 2**32 - 1])))
    return bytes(data)


def _rclpy(data):
    try:
        return deserialize_message(data, PointCloud2)
    except Exception:  # rclpy raises assorted types on bad CDR
        return None


@FUZZ
@given(cdr_bytes())
def test_the_fast_cdr_reader_reads_what_rclpy_reads_or_gives_up(data):
    fast = cloud_from_cdr(data)
    if fast is None:
        return
    full = _rclpy(data)
    assume(full is not None)            # both readers must agree where rclpy reads it
    assert (fast.sec, fast.nanosec, fast.frame_id) == (
        full.header.stamp.sec, full.header.stamp.nanosec, full.header.frame_id)
    assert (fast.height, fast.width, fast.is_bigendian, fast.point_step, fast.row_step) == (
        full.height, full.width, full.is_bigendian, full.point_step, full.row_step)
    assert [tuple(f) for f in fast.fields] == [
        (f.name, f.offset, f.datatype, f.count) for f in full.fields]
    assert bytes(fast.data) == bytes(full.data)
    try:
        markers = markers_from_cloud(fast, N_MARKERS)
    except CloudFormatError:
        with pytest.raises(CloudFormatError):
            markers_from_cloud(full, N_MARKERS)
        return
    np.testing.assert_array_equal(markers, markers_from_cloud(full, N_MARKERS))


@pytest.fixture(scope='module')
def process_run():
    return _Run(FOURBAR, load_params(config_path('kc_node.yaml')), '/markers')


@FUZZ
@given(cdr_bytes(), st.integers(0, 2**40))
def test_any_bytes_into_the_process_frame_reader_are_dropped_or_processed(process_run, data,
                                                                          log_ns):
    stream = process_run.stream
    before = (stream.frames_in, stream.frames_out, sum(stream.dropped.values()))
    out = process_run.frame(data, log_ns)       # no exception may escape
    after = (stream.frames_in, stream.frames_out, sum(stream.dropped.values()))
    assert after[0] == before[0] + 1
    assert 'internal_error' not in stream.dropped, stream.first_drops.get('internal_error')
    assert all(isinstance(b, bytes) and math.isfinite(ns) for _, b, ns in out)


def test_a_signalling_nan_is_a_missing_marker_without_a_warning(recwarn):
    msg = cloud_from_points(np.ones((N_MARKERS, 3)), Header(), dtype=np.float32)
    data = bytearray(msg.data)
    data[0:4] = b'\x01\x00\x80\x7f'          # float32 signalling NaN as x of the first point
    msg.data = bytes(data)
    markers = markers_from_cloud(msg, N_MARKERS)
    assert np.isnan(markers[0]).all() and (markers[1] == 1.0).all()
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
