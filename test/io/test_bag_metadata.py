"""
Tests of the ``rosbag2`` metadata record (kc_ros.io.bag_metadata) in every bag the tools write.

Each bag is read with the independent reader of the ``mcap`` package; the record's YAML is
checked against the bag's own summary and against the fields rosbag2 Jazzy's decoder
(rosbag2_storage/yaml.hpp, metadata version 9) reads.
"""

from mcap.reader import make_reader
import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
import yaml

from kc_ros.bag import main
from kc_ros.io.bag_metadata import NO_MESSAGE_NS
from kc_ros.io.bagio import BagReader, BagWriter
from kc_ros.ros.conversions import stamp_from_ns
from test_mocap_files import write_trc

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

ROOT_KEYS = ('version', 'storage_identifier', 'duration', 'starting_time', 'message_count',
             'topics_with_message_count', 'compression_format', 'compression_mode',
             'relative_file_paths', 'files', 'custom_data', 'ros_distro')
QOS_KEYS = ('history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
            'liveliness', 'liveliness_lease_duration', 'avoid_ros_namespace_conventions')


def rosbag2_records(path):
    """The (name, metadata dict) of every Metadata record, read with the mcap package."""
    with open(path, 'rb') as f:
        reader = make_reader(f)
        header = reader.get_header()
        return header, [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]


def check_metadata(path, distro):
    """The record is rosbag2's and agrees with the bag; returns the parsed YAML."""
    header, records = rosbag2_records(path)
    assert header.profile == 'ros2'
    assert [name for name, _ in records] == ['rosbag2']
    record = records[0][1]
    assert list(record) == ['serialized_metadata']
    meta = yaml.safe_load(record['serialized_metadata'])
    assert tuple(meta) == ROOT_KEYS
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['ros_distro'] == distro
    summary = BagReader(path).summary()
    assert meta['message_count'] == summary['message_count'] > 0
    assert meta['starting_time'] == {'nanoseconds_since_epoch': summary['start_ns']}
    assert meta['duration'] == {'nanoseconds': summary['end_ns'] - summary['start_ns']}
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in meta['topics_with_message_count']}
    assert counts == summary['topic_counts']
    topics = BagReader(path).topics()
    for entry in meta['topics_with_message_count']:
        topic = entry['topic_metadata']
        assert topic['type'] == topics[topic['name']].msg_type
        assert topic['serialization_format'] == 'cdr'
        assert topic['type_description_hash'].startswith('RIHS01_')
        assert topic['offered_qos_profiles'] == topics[topic['name']].qos_profiles
        for profile in topic['offered_qos_profiles']:
            assert tuple(profile) == QOS_KEYS
    assert meta['relative_file_paths'] == [path.name]   # the final name, not the temporary's
    assert meta['files'] == [{'path': path.name, 'starting_time': meta['starting_time'],
                              'duration': meta['duration'],
                              'message_count': meta['message_count']}]
    assert meta['compression_format'] == meta['compression_mode'] == ''
    assert meta['custom_data'] is None
    return meta


def test_fourbar_process_and_import_write_the_rosbag2_record(tmp_path, monkeypatch):
    monkeypatch.delenv('ROS_DISTRO', raising=False)   # then the layout's distro: jazzy
    fourbar, out = tmp_path / 'fb.mcap', tmp_path / 'out.mcap'
    assert main(['fourbar', str(fourbar), '--noise', 'none', '--duration', '0.3']) == 0
    meta = check_metadata(fourbar, 'jazzy')
    assert meta['message_count'] == 5 * 31
    assert main(['process', str(fourbar), str(out)]) == 0
    check_metadata(out, 'jazzy')
    rng = np.random.default_rng(7)
    trc = write_trc(tmp_path / 'm.trc', ['A', 'B'], rng.uniform(-500, 500, size=(4, 2, 3)))
    imported = tmp_path / 'trc.mcap'
    assert main(['import', str(trc), str(imported)]) == 0
    meta = check_metadata(imported, 'jazzy')
    assert meta['message_count'] == 4 and meta['duration'] == {'nanoseconds': 30_000_000}


def test_ros_distro_follows_the_environment_and_an_empty_bag(tmp_path, monkeypatch):
    monkeypatch.setenv('ROS_DISTRO', 'rolling')
    path = tmp_path / 'w.mcap'
    with BagWriter(path) as bag:
        bag.add_topic('/a', PointCloud2, qos='best_effort', depth=3)
        bag.add_topic('/b', PointCloud2)
        for k, ns in enumerate((5_000, 2_000, 9_000)):   # log times out of order
            bag.write('/a' if k % 2 else '/b', PointCloud2(header=Header(
                stamp=stamp_from_ns(ns))), ns)
    meta = check_metadata(path, 'rolling')
    assert meta['starting_time']['nanoseconds_since_epoch'] == 2_000
    assert meta['duration']['nanoseconds'] == 7_000
    a = next(t for t in meta['topics_with_message_count'] if t['topic_metadata']['name'] == '/a')
    assert a['message_count'] == 1
    assert a['topic_metadata']['offered_qos_profiles'][0]['reliability'] == 'best_effort'
    assert a['topic_metadata']['offered_qos_profiles'][0]['depth'] == 3
    # yaml-cpp's layout: "" for empty strings, ~ for the empty custom_data
    text = rosbag2_records(path)[1][0][1]['serialized_metadata']
    assert 'compression_format: ""\n' in text and 'custom_data: ~\n' in text
    empty = tmp_path / 'e.mcap'
    with BagWriter(empty) as bag:
        bag.add_topic('/a', PointCloud2)
    meta = yaml.safe_load(rosbag2_records(empty)[1][0][1]['serialized_metadata'])
    assert meta['message_count'] == 0 and meta['duration'] == {'nanoseconds': 0}
    assert meta['starting_time'] == {'nanoseconds_since_epoch': NO_MESSAGE_NS}
    assert meta['topics_with_message_count'][0]['message_count'] == 0
