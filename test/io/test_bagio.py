"""Tests of kc_ros.io.bagio: bags written here, read back by an independent reader (mcap_ros2)."""

import re
from types import SimpleNamespace

from mcap.reader import make_reader
from mcap.writer import IndexType, Writer
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
import yaml

from kc_ros.core.errors import BagError
from kc_ros.io.bagio import (BagReader, BagWriter, ChannelInfo, message_definition,
                             qos_profile_from_metadata, qos_profiles_from_metadata, qos_yaml,
                             type_name)
from kc_ros.ros.conversions import (cloud_from_points, diagnostics_from_stats,
                                    joint_state_from_estimate, markers_from_cloud, stamp_from_ns,
                                    stamp_to_ns, trajectory_from_estimate)

# lark (under rosidl type support) imports the deprecated sre_parse/sre_constants
pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

T0 = 1_700_000_000_000_000_000
DT = 10_000_000  # 100 Hz
N_FRAMES = 50
TOPICS = {'/markers': 'sensor_msgs/msg/PointCloud2',
          '/consistent/coordinates': 'trajectory_msgs/msg/JointTrajectory',
          '/joint_states': 'sensor_msgs/msg/JointState',
          '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}
MODEL = SimpleNamespace(coordinate_names=('P1.x', 'P1.y', 'crank'), angle_names=('crank',),
                        angle_index=np.array([2]))


def frame(i):
    """Input and outputs of frame i, as the node would publish them."""
    rng = np.random.default_rng(i)
    header = Header(stamp=stamp_from_ns(T0 + i * DT), frame_id='world')
    markers = rng.normal(size=(4, 3))
    if i % 7 == 3:
        markers[1] = np.nan
    est = SimpleNamespace(q=rng.normal(size=3), qd=rng.normal(size=3), qdd=rng.normal(size=3))
    stats = {'level': 'OK' if i % 2 else 'WARN', 'message': f'frame {i}', 'frames_in': i}
    return {'/markers': cloud_from_points(markers, header, dtype=np.float32),
            '/consistent/coordinates': trajectory_from_estimate(est, MODEL, header),
            '/joint_states': joint_state_from_estimate(est, MODEL, header),
            '/diagnostics': diagnostics_from_stats(stats, header.stamp, 'kc_node', 'subject')}


def write_bag(path, chunk_size=768 * 1024, **kwargs):
    with BagWriter(path, chunk_size=chunk_size, **kwargs) as bag:
        bag.add_topic('/markers', TOPICS['/markers'], qos='best_effort', depth=5)
        for topic, msg_type in list(TOPICS.items())[1:]:
            bag.add_topic(topic, msg_type)
        for i in range(N_FRAMES):
            for topic, msg in frame(i).items():
                bag.write(topic, msg, T0 + i * DT + 1000, T0 + i * DT + 500)
    return path


@pytest.fixture
def bag(tmp_path):
    return write_bag(tmp_path / 'run.mcap')


def decoded(path, topics=None):
    """(topic, decoded, log time, publish time) by the independent mcap_ros2 decoder."""
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(c.topic, d, m.log_time, m.publish_time)
                for _, c, m, d in reader.iter_decoded_messages(topics=topics)]


def stamp_ns(stamp):
    return stamp.sec * 10**9 + stamp.nanosec


# ---------------------------------------------------------------- independent reader

def test_independent_decoder_reads_every_value(bag):
    messages = decoded(bag)
    assert len(messages) == 4 * N_FRAMES
    by_frame = {}
    for topic, msg, log_time, publish_time in messages:
        i, rest = divmod(log_time - T0 - 1000, DT)
        assert rest == 0 and publish_time == log_time - 500
        by_frame.setdefault(i, {})[topic] = msg
    for i, written in ((i, frame(i)) for i in range(N_FRAMES)):
        got = by_frame[i]
        for topic in TOPICS:
            assert stamp_ns(got[topic].header.stamp) == T0 + i * DT
            assert got[topic].header.frame_id == written[topic].header.frame_id
        cloud, want = got['/markers'], written['/markers']
        assert (cloud.width, cloud.height, cloud.point_step, cloud.row_step) == (4, 1, 12, 48)
        assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
            (f.name, f.offset, f.datatype, f.count) for f in want.fields]
        assert bytes(cloud.data) == bytes(want.data)
        assert cloud.is_dense == want.is_dense and cloud.is_bigendian is False
        traj, want = got['/consistent/coordinates'], written['/consistent/coordinates']
        assert list(traj.joint_names) == list(MODEL.coordinate_names)
        for key in ('positions', 'velocities', 'accelerations'):
            assert list(getattr(traj.points[0], key)) == list(getattr(want.points[0], key))
        js, want = got['/joint_states'], written['/joint_states']
        assert list(js.name) == ['crank'] and list(js.position) == list(want.position)
        assert list(js.velocity) == list(want.velocity) and list(js.effort) == []
        (status,), want = got['/diagnostics'].status, written['/diagnostics'].status[0]
        assert status.name == 'kc_node: kinematic consistency'
        assert bytes([status.level]) == want.level
        assert (status.message, status.hardware_id) == (want.message, 'subject')
        assert [(kv.key, kv.value) for kv in status.values] == [('frames_in', str(i))]


def test_file_layout_is_ros2_profile(bag):
    with open(bag, 'rb') as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
    assert header.profile == 'ros2' and 'kc_ros' in header.library
    assert {c.topic for c in summary.channels.values()} == set(TOPICS)
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert schema.name == TOPICS[channel.topic]
        assert schema.encoding == 'ros2msg' and channel.message_encoding == 'cdr'
        assert channel.metadata['topic_type_hash'].startswith('RIHS01_')
        (profile,) = yaml.safe_load(channel.metadata['offered_qos_profiles'])
        assert set(profile) == {
            'history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
            'liveliness', 'liveliness_lease_duration', 'avoid_ros_namespace_conventions'}
        want = ('best_effort', 5) if channel.topic == '/markers' else ('reliable', 10)
        assert (profile['reliability'], profile['depth']) == want
    assert len(summary.schemas) == 4
    assert summary.chunk_indexes and all(c.compression == 'zstd' for c in summary.chunk_indexes)
    stats = summary.statistics
    assert stats.message_count == 4 * N_FRAMES
    assert stats.message_start_time == T0 + 1000
    assert stats.message_end_time == T0 + (N_FRAMES - 1) * DT + 1000


def test_schema_text_is_built_like_rosbag2():
    text = message_definition('sensor_msgs/msg/PointCloud2')
    parts = text.split('\n' + '=' * 80 + '\n')
    assert parts[0].startswith('# This message holds a collection of N-dimensional points')
    assert [p.splitlines()[0] for p in parts[1:]] == [
        'MSG: sensor_msgs/PointField', 'MSG: std_msgs/Header', 'MSG: builtin_interfaces/Time']
    assert 'uint8 FLOAT32 = 7' in parts[1] and 'int32 sec' in parts[3]
    # nested dependencies appear once, depth first (KeyValue under DiagnosticStatus)
    heads = re.findall(r'^MSG: (\S+)$', message_definition('diagnostic_msgs/DiagnosticArray'),
                       re.M)
    assert heads == ['diagnostic_msgs/DiagnosticStatus', 'diagnostic_msgs/KeyValue',
                     'std_msgs/Header', 'builtin_interfaces/Time']
    heads = re.findall(r'^MSG: (\S+)$', message_definition('trajectory_msgs/JointTrajectory'),
                       re.M)
    assert sorted(heads) == sorted(set(heads))
    assert 'builtin_interfaces/Duration' in heads and 'std_msgs/Header' in heads


def test_qos_yaml_layout():
    assert qos_yaml('best_effort', depth=7) == '\n'.join([
        '- history: keep_last', '  depth: 7', '  reliability: best_effort',
        '  durability: volatile', '  deadline:', '    sec: 9223372036', '    nsec: 854775807',
        '  lifespan:', '    sec: 9223372036', '    nsec: 854775807', '  liveliness: automatic',
        '  liveliness_lease_duration:', '    sec: 9223372036', '    nsec: 854775807',
        '  avoid_ros_namespace_conventions: false'])
    profile = {'durability': 'transient_local', 'depth': 1, 'deadline': {'sec': 1, 'nsec': 5}}
    (parsed,) = yaml.safe_load(qos_yaml(profile))
    assert parsed['durability'] == 'transient_local' and parsed['depth'] == 1
    assert parsed['deadline'] == {'sec': 1, 'nsec': 5} and parsed['reliability'] == 'reliable'
    with pytest.raises(ValueError, match="'reliable', 'best_effort' or a profile"):
        qos_yaml('fast')


def test_qos_yaml_from_rclpy_profile():
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    qos = QoSProfile(depth=3, reliability=ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL,
                     deadline=Duration(seconds=2, nanoseconds=7))
    (parsed,) = yaml.safe_load(qos_yaml(qos))
    assert (parsed['history'], parsed['depth']) == ('keep_last', 3)
    assert (parsed['reliability'], parsed['durability']) == ('best_effort', 'transient_local')
    assert parsed['deadline'] == {'sec': 2, 'nsec': 7}
    assert parsed['lifespan'] == {'sec': 9223372036, 'nsec': 854775807}


def test_qos_profile_from_metadata():
    meta = {'offered_qos_profiles': qos_yaml('best_effort', depth=5)}
    assert qos_profile_from_metadata(meta) == {
        'reliability': 'best_effort', 'durability': 'volatile', 'history': 'keep_last',
        'depth': 5}
    # Humble bags: integer policies, history unknown (3), depth 0, as recorded from the graph
    humble = ('- history: 3\n  depth: 0\n  reliability: 2\n  durability: 1\n  deadline:\n'
              '    sec: 9223372036\n    nsec: 854775807\n  liveliness: 1\n'
              '  avoid_ros_namespace_conventions: false')
    assert qos_profiles_from_metadata(humble)[0]['durability'] == 'transient_local'
    assert qos_profile_from_metadata(humble) == {
        'reliability': 'best_effort', 'durability': 'transient_local', 'history': 'keep_last',
        'depth': 10}
    mixed = qos_yaml('best_effort') + '\n' + qos_yaml('reliable')
    assert qos_profile_from_metadata(mixed)['reliability'] == 'reliable'  # rosbag2's fallback
    assert qos_profile_from_metadata({})['depth'] == 10
    with pytest.raises(ValueError, match='not a list of QoS profiles'):
        qos_profiles_from_metadata('just text')


# ---------------------------------------------------------------- own reader

def test_own_reader_round_trip(bag):
    reader = BagReader(bag)
    topics = reader.topics()
    assert {t: (i.msg_type, i.message_count) for t, i in topics.items()} == {
        t: (msg_type, N_FRAMES) for t, msg_type in TOPICS.items()}
    assert topics['/markers'].qos_profiles[0]['reliability'] == 'best_effort'
    summary = reader.summary()
    assert summary['start_ns'] == T0 + 1000
    assert summary['end_ns'] == T0 + (N_FRAMES - 1) * DT + 1000
    assert summary['message_count'] == 4 * N_FRAMES
    assert summary['profile'] == 'ros2' and summary['indexed'] and summary['complete']
    clouds = list(reader.messages(topics='/markers'))
    assert len(clouds) == N_FRAMES
    for i, (topic, msg, log_time, publish_time) in enumerate(clouds):
        want = frame(i)['/markers']
        assert topic == '/markers' and isinstance(msg, PointCloud2)
        assert (log_time, publish_time) == (T0 + i * DT + 1000, T0 + i * DT + 500)
        assert stamp_to_ns(msg.header.stamp) == T0 + i * DT
        np.testing.assert_array_equal(markers_from_cloud(msg, 4), markers_from_cloud(want, 4))
    raw = list(reader.messages(topics=['/joint_states', '/diagnostics'], decode=False))
    assert len(raw) == 2 * N_FRAMES
    assert [t for t, _, _, _ in raw[:4]] == ['/joint_states', '/diagnostics'] * 2
    for k, (topic, data, _, _) in enumerate(raw):
        assert isinstance(data, bytes)
        assert reader.decode(topic, data) == frame(k // 2)[topic]


def test_messages_come_in_log_time_order(tmp_path):
    path = tmp_path / 'unordered.mcap'
    with BagWriter(path, chunk_size=200) as bag:
        bag.add_topic('/a', 'std_msgs/msg/Header')
        bag.add_topic('/b', 'std_msgs/Header')
        for t in (50, 10, 40, 20, 30):
            bag.write('/a', Header(frame_id=str(t)), t)
            bag.write('/b', Header(frame_id=str(t)), t + 1, publish_time_ns=7)
    times = [(log, topic, msg.frame_id) for topic, msg, log, _ in BagReader(path).messages()]
    assert times == sorted(times) and len(times) == 10


def test_copy_topics_through_unchanged(bag, tmp_path):
    src = BagReader(bag)
    out = tmp_path / 'copy.mcap'
    with BagWriter(out) as dst:
        for topic in src.topics():
            dst.add_channel(topic, src.channel_info(topic))
        dst.add_channel('/json', ChannelInfo('', '', b'', 'json', {'k': 'v'}))
        for topic, data, log_time, publish_time in src.messages(decode=False):
            dst.write_serialized(topic, data, log_time, publish_time)
        dst.write_serialized('/json', b'{"a": 1}', T0)
    # mcap_ros2 builds new classes per reader: compare the decoded values by repr
    assert [repr(m) for m in decoded(out, topics=list(TOPICS))] == [repr(m) for m in decoded(bag)]
    copied = BagReader(out)
    for topic in TOPICS:
        assert copied.channel_info(topic) == src.channel_info(topic)
    assert list(copied.messages(decode=False)) == [('/json', b'{"a": 1}', T0, T0)] + list(
        src.messages(decode=False))
    with pytest.raises(BagError, match="cannot decode message encoding 'json'"):
        list(copied.messages(topics='/json'))
    first = [(t, m.header.stamp.nanosec) for t, m, _, _ in copied.messages(topics=list(TOPICS))]
    assert first == [(t, m.header.stamp.nanosec) for t, m, _, _ in src.messages()]


def test_given_schema_text(tmp_path):
    path = tmp_path / 'given.mcap'
    definition = message_definition('std_msgs/Header')
    with BagWriter(path) as bag:
        bag.add_topic('/h', 'std_msgs/msg/Header', definition=definition,
                      metadata={'extra': '1'})
        bag.write('/h', Header(frame_id='x'), 5)
    ((topic, msg, log_time, _),) = decoded(path)
    assert (topic, msg.frame_id, log_time) == ('/h', 'x', 5)
    info = BagReader(path).channel_info('/h')
    assert info.schema_data == definition.encode() and info.metadata['extra'] == '1'


# ---------------------------------------------------------------- atomic write, errors

def test_exception_inside_with_leaves_nothing(tmp_path):
    path = tmp_path / 'broken.mcap'
    with pytest.raises(RuntimeError, match='boom'):
        with BagWriter(path) as bag:
            bag.add_topic('/markers', 'sensor_msgs/msg/PointCloud2')
            bag.write('/markers', frame(0)['/markers'], T0)
            raise RuntimeError('boom')
    assert list(tmp_path.iterdir()) == []


def test_old_file_untouched_on_failure(bag):
    before = bag.read_bytes()
    with pytest.raises(RuntimeError):
        with BagWriter(bag, force=True):
            raise RuntimeError('fail')
    assert bag.read_bytes() == before
    assert sorted(p.name for p in bag.parent.iterdir()) == ['run.mcap']


def test_no_partial_file_visible_while_writing(tmp_path):
    path = tmp_path / 'live.mcap'
    with BagWriter(path) as bag:
        bag.add_topic('/h', 'std_msgs/msg/Header')
        bag.write('/h', Header(), 1)
        assert not path.exists()
        assert [p.name.startswith('.live.mcap.') for p in tmp_path.iterdir()] == [True]
    assert [p.name for p in tmp_path.iterdir()] == ['live.mcap']


def test_refuse_overwrite_without_force(bag):
    before = bag.read_bytes()
    with pytest.raises(BagError, match=re.escape(str(bag)) + '.*exists'):
        BagWriter(bag)
    assert bag.read_bytes() == before
    with BagWriter(bag, force=True) as new:
        new.add_topic('/h', 'std_msgs/msg/Header')
    assert BagReader(bag).topics()['/h'].message_count == 0


def test_writer_misuse(tmp_path):
    with pytest.raises(ValueError, match='compression'):
        BagWriter(tmp_path / 'a.mcap', compression='bz2')
    with pytest.raises(BagError, match='cannot write'):
        BagWriter(tmp_path / 'missing_dir' / 'a.mcap')
    with BagWriter(tmp_path / 'b.mcap', compression='none') as bag:
        bag.add_topic('/h', 'std_msgs/msg/Header')
        bag.add_topic('/h', 'std_msgs/msg/Header')  # same type again: no-op
        with pytest.raises(BagError, match='topic /h already has type std_msgs/msg/Header'):
            bag.add_topic('/h', 'sensor_msgs/msg/PointCloud2')
        with pytest.raises(BagError, match='topic /x was not added'):
            bag.write('/x', Header(), 1)
        with pytest.raises(BagError, match='has type std_msgs/msg/Header, not sensor_msgs'):
            bag.write('/h', PointCloud2(), 1)
        with pytest.raises(BagError, match='no .msg definition installed for nope_msgs'):
            bag.add_topic('/n', 'nope_msgs/msg/Thing')
        with pytest.raises(ValueError, match='non-negative'):
            bag.write('/h', Header(), -1)
        bag.write('/h', Header(), 1)
    with open(tmp_path / 'b.mcap', 'rb') as f:
        assert {c.compression for c in make_reader(f).get_summary().chunk_indexes} == {''}
    with pytest.raises(BagError, match='closed'):
        bag.write('/h', Header(), 1)


def test_truncated_file_reads_up_to_the_break(tmp_path):
    path = write_bag(tmp_path / 'cut.mcap', chunk_size=2000)
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    reader = BagReader(path)
    summary = reader.summary()
    assert not summary['complete'] and not summary['indexed']
    assert 'cut.mcap' in summary['error'] and 'byte' in summary['error']
    assert 0 < summary['message_count'] < 4 * N_FRAMES
    got = []
    with pytest.raises(BagError, match=r'cut\.mcap: truncated or corrupt near byte \d+, '
                                       r'after \d+ messages'):
        for item in reader.messages():
            got.append(item)
    assert len(got) == summary['message_count']
    for k, (topic, msg, log_time, _) in enumerate(got):
        i = k // 4
        assert log_time == T0 + i * DT + 1000
        assert msg == frame(i)[topic]


def test_corrupt_chunk_is_reported(tmp_path):
    path = write_bag(tmp_path / 'flip.mcap', chunk_size=2000)
    data = bytearray(path.read_bytes())
    with open(path, 'rb') as f:
        chunk = make_reader(f).get_summary().chunk_indexes[3]
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle:middle + 16] = bytes(16)
    path.write_bytes(bytes(data))
    with pytest.raises(BagError, match=r'flip\.mcap: truncated or corrupt near byte \d+, '
                                       r'after \d+ messages'):
        list(BagReader(path).messages())


def test_unreadable_files(tmp_path):
    with pytest.raises(BagError, match='nothing.mcap: cannot read'):
        BagReader(tmp_path / 'nothing.mcap')
    text = tmp_path / 'text.mcap'
    text.write_text('hello, this is not a bag at all')
    with pytest.raises(BagError, match='text.mcap: not an MCAP file'):
        BagReader(text)


def test_file_without_summary_is_read_linearly(tmp_path):
    path = tmp_path / 'nosummary.mcap'
    with open(path, 'wb') as f:
        writer = Writer(f, repeat_channels=False, repeat_schemas=False, use_statistics=False,
                        use_summary_offsets=False, index_types=IndexType(0))
        writer.start(profile='ros2', library='test')
        schema = writer.register_schema('std_msgs/msg/Header', 'ros2msg',
                                        message_definition('std_msgs/Header').encode())
        channel = writer.register_channel('/h', 'cdr', schema, {})
        for t in range(3):
            writer.add_message(channel, t, serialize_message(Header(frame_id=str(t))), t)
        writer.finish()
    reader = BagReader(path)
    assert reader.summary()['complete'] and not reader.summary()['indexed']
    assert reader.topics()['/h'].message_count == 3
    assert [m.frame_id for _, m, _, _ in reader.messages()] == ['0', '1', '2']


def test_decode_errors(tmp_path):
    path = tmp_path / 'foreign.mcap'
    with BagWriter(path) as bag:
        bag.add_channel('/x', ChannelInfo('nope_msgs/msg/Thing', 'ros2msg', b'int32 a', 'cdr',
                                          {}))
        bag.write_serialized('/x', b'\x00\x01\x00\x00\x05\x00\x00\x00', 1)
        bag.add_topic('/h', 'std_msgs/msg/Header')
        bag.write_serialized('/h', b'\x00\x01', 2)
    reader = BagReader(path)
    assert reader.topics()['/x'].msg_type == 'nope_msgs/msg/Thing'
    with pytest.raises(BagError, match='topic /x: schema refused: type nope_msgs/msg/Thing is'):
        list(reader.messages(topics='/x'))
    with pytest.raises(BagError, match='topic /h: cannot deserialize message 0'):
        list(reader.messages(topics='/h'))
    with pytest.raises(BagError, match='no topic /y'):
        reader.channel_info('/y')


def test_type_names():
    assert type_name('sensor_msgs/PointCloud2') == 'sensor_msgs/msg/PointCloud2'
    assert type_name(PointCloud2) == 'sensor_msgs/msg/PointCloud2'
    with pytest.raises(ValueError, match='not a ROS message type name'):
        type_name('PointCloud2')
