"""
Inputs that ``kc_bag process`` refuses, drops or restarts on (README, Inputs it refuses).

Oracles: the exit status and the one-line error, the summary's counters, no output left
behind on an error, and `process` of the same frames in a plain one-channel bag.
"""

from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import Writer
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from kc_ros.bag import main
from kc_ros.io.bag_types import message_definition
from kc_ros.io.bagio import BagWriter
from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns
from kc_ros.studies.benchmark import make_fourbar_trial

# lark (under rosidl type support) imports the deprecated sre_parse/sre_constants
pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

PARAMS = Path(__file__).resolve().parents[2] / 'config' / 'kc_node.yaml'
DT = 10_000_000     # ns, 100 Hz
CLOUD = 'sensor_msgs/msg/PointCloud2'


def cloud_bytes(markers, ns, nanosec=None):
    """CDR of a /markers cloud stamped ``ns`` (or with this raw nanosec, sec = ns // 1e9)."""
    header = Header(stamp=stamp_from_ns(ns), frame_id='lab')
    if nanosec is not None:
        header.stamp.nanosec = nanosec
    return serialize_message(cloud_from_points(np.column_stack([markers, np.zeros(2)]),
                                               header))


@pytest.fixture(scope='module')
def markers():
    return make_fourbar_trial('gaussian', seed=2, duration=1.5)[1]   # loops back > 1 s


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def write_bag(path, frames, topic='/markers'):
    """A one-channel bag of (log ns, CDR bytes) on ``topic``."""
    with BagWriter(path) as bag:
        bag.add_topic(topic, PointCloud2)
        for ns, data in frames:
            bag.write_serialized(topic, data, ns)
    return path


def coordinates(path):
    """{stamp ns: (q, qd, qdd)} of /consistent/coordinates, read with mcap_ros2."""
    from mcap_ros2.decoder import DecoderFactory
    out = {}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, _, msg in reader.iter_decoded_messages(topics=['/consistent/coordinates']):
            p = msg.points[0]
            ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            out[ns] = (p.positions, p.velocities, p.accelerations)
    return out


def test_a_bag_without_message_on_the_input_topic_exits_1_listing_its_topics(
        tmp_path, capsys, markers):
    raw = tmp_path / 'empty.mcap'
    with BagWriter(raw) as bag:
        bag.add_topic('/markers', PointCloud2)
        bag.add_topic('/mocap/markers', PointCloud2)
        bag.write_serialized('/mocap/markers', cloud_bytes(markers[0], 0), 0)
    code, out, err = run(capsys, 'process', raw, tmp_path / 'out.mcap', '--params', PARAMS)
    assert code == 1 and out == ''
    assert 'no message on the input topic /markers' in err
    assert '/markers (0), /mocap/markers (1)' in err and 'Traceback' not in err
    assert not (tmp_path / 'out.mcap').exists()


def two_channel_bag(path, markers, statistics):
    """/markers on two channels: even frames on one, odd on the other, written in turn."""
    with open(path, 'wb') as f:
        writer = Writer(f, use_statistics=statistics)
        writer.start(profile='ros2', library='test')
        schema = writer.register_schema(CLOUD, 'ros2msg', message_definition(CLOUD).encode())
        channels = [writer.register_channel('/markers', 'cdr', schema) for _ in range(2)]
        for parity, channel in enumerate(channels):
            for k in range(parity, len(markers), 2):
                writer.add_message(channel, k * DT, cloud_bytes(markers[k], k * DT), k * DT)
        writer.finish()
    return path


def test_two_channels_of_the_input_topic_are_merged_by_log_time(tmp_path, capsys, markers):
    frames = [(k * DT, cloud_bytes(m, k * DT)) for k, m in enumerate(markers)]
    plain = write_bag(tmp_path / 'plain.mcap', frames)
    two = two_channel_bag(tmp_path / 'two.mcap', markers, statistics=True)
    for name, raw in (('plain', plain), ('two', two)):
        code, out, err = run(capsys, 'process', raw, tmp_path / f'{name}.out.mcap',
                             '--params', PARAMS)
        assert code == 0, err
        assert f'{len(markers)} frames in (/markers), {len(markers)} out, 0 dropped' in out
    want, got = coordinates(tmp_path / 'plain.out.mcap'), coordinates(tmp_path / 'two.out.mcap')
    assert sorted(got) == sorted(want) and len(got) == len(markers)
    for ns in want:
        np.testing.assert_array_equal(np.array(got[ns]), np.array(want[ns]))


def test_two_channels_in_a_bag_without_index_are_refused_naming_them(
        tmp_path, capsys, markers):
    raw = two_channel_bag(tmp_path / 'two.mcap', markers, statistics=False)
    code, out, err = run(capsys, 'process', raw, tmp_path / 'out.mcap', '--params', PARAMS)
    assert code == 2 and 'Traceback' not in err
    assert 'topic /markers has 2 channels (ids 1, 2)' in err and 'file order' in err
    assert not (tmp_path / 'out.mcap').exists()


def test_a_bad_stamp_is_dropped_and_a_looping_bag_restarts(tmp_path, capsys, markers):
    n = len(markers)
    frames = [(k * DT, cloud_bytes(m, k * DT)) for k, m in enumerate(markers)]
    frames[7] = (7 * DT, cloud_bytes(markers[7], 7 * DT, nanosec=4_000_000_000))
    loop = [((n + k) * DT, cloud_bytes(m, k * DT)) for k, m in enumerate(markers)]   # again
    raw = write_bag(tmp_path / 'loop.mcap', frames + loop)
    code, out, err = run(capsys, 'process', raw, tmp_path / 'out.mcap', '--params', PARAMS)
    assert code == 0, err
    n_jump = 10                                     # input.stamp_jump_frames
    assert f'{2 * n} frames in (/markers), {2 * n - 1 - n_jump} out' in out
    assert 'dropped 1 x bad_stamp' in out and f'dropped {n_jump} x stamp_jump' in out
    assert 'recovery: resets 1' in out
    # the second pass, from its frame n_jump on, is a stream started there
    again = write_bag(tmp_path / 'again.mcap', loop[n_jump:])
    assert run(capsys, 'process', again, tmp_path / 'again.out.mcap', '--params', PARAMS)[0] == 0
    want = coordinates(tmp_path / 'again.out.mcap')
    got = coordinates(tmp_path / 'out.mcap')        # the stamps of both passes: the last
    assert len(want) == n - n_jump
    for ns in want:
        np.testing.assert_allclose(np.array(got[ns]), np.array(want[ns]), rtol=0, atol=1e-12)
