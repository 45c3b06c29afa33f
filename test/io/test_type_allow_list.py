"""
A bag's schema names never choose a module to import: message classes come from an allow-list.

A module planted on ``sys.path`` records being imported; bags whose channels name it
(``kcevil_msgs/msg/Thing``) are refused by ``score``, ``plot`` and ``replay``
(named topic: an error; every topic: skipped and reported) and copied unchanged by
``process`` and ``info``, and the module is never imported.
"""

import ast
import os
from pathlib import Path
import re
import sys

import pytest
from std_msgs.msg import Header

from kc_ros.bag import main
from kc_ros.core.errors import BagError
from kc_ros.io.bag_types import MESSAGE_TYPES, message_class, type_name, TypeNotAllowed
from kc_ros.io.bagio import BagReader, BagWriter, ChannelInfo

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / 'config' / 'kc_node.yaml'
EVIL = 'kcevil_msgs/msg/Thing'
# one of 230-232 (the highest valid ids): the node tests use 100-199, the live tests 200-229
DOMAIN = 230 + os.getpid() % 3


@pytest.fixture
def planted(tmp_path, monkeypatch):
    """A package ``kcevil_msgs`` (with ``msg.Thing``) on sys.path; returns its import flag."""
    pkg = tmp_path / 'site' / 'kcevil_msgs'
    (pkg / 'msg').mkdir(parents=True)
    flag = tmp_path / 'IMPORTED'
    code = f'open({str(flag)!r}, "a").write(__name__ + "\\n")\n'
    (pkg / '__init__.py').write_text(code)
    (pkg / 'msg' / '__init__.py').write_text(code + 'class Thing:\n    pass\n')
    monkeypatch.syspath_prepend(str(tmp_path / 'site'))
    yield flag
    for name in [m for m in sys.modules if m.split('.')[0] == 'kcevil_msgs']:
        del sys.modules[name]


def not_imported(flag):
    return not flag.exists() and not any(m.startswith('kcevil_msgs') for m in sys.modules)


def evil_channel(writer, topic):
    writer.add_channel(topic, ChannelInfo(EVIL, 'ros2msg', b'int32 a', 'cdr', {}))
    writer.write_serialized(topic, b'\x00\x01\x00\x00\x05\x00\x00\x00', 1)


def test_the_planted_module_would_run_if_imported(planted):
    """The oracle of the other tests: importing it leaves the flag."""
    import importlib
    importlib.import_module('kcevil_msgs.msg')
    assert planted.read_text().split() == ['kcevil_msgs', 'kcevil_msgs.msg']


def test_message_class_refuses_names_off_the_list(planted):
    for name in (EVIL, 'os/msg/system', 'kcevil_msgs/Thing'):
        with pytest.raises(TypeNotAllowed, match='is not one kc_ros reads or writes'):
            message_class(name)
    assert not_imported(planted) and 'os.msg' not in sys.modules


def test_every_allowed_type_resolves_to_its_class():
    for name in MESSAGE_TYPES:
        try:
            cls = message_class(name)
        except ImportError:
            assert name.startswith('mocap4r2_msgs/'), f'{name} is not installed'
            continue
        assert type_name(cls) == name


def test_every_message_type_the_code_names_is_allowed():
    """Every ``pkg_msgs.msg`` import and ``'pkg_msgs/msg/Type'`` string of kc_ros."""
    used = set()
    for path in (ROOT / 'kc_ros').rglob('*.py'):
        text = path.read_text()
        used.update(re.findall(r"'([a-z0-9_]+_msgs/msg/[A-Za-z0-9]+)'", text))
        for node in ast.walk(ast.parse(text)):
            if (isinstance(node, ast.ImportFrom) and node.module
                    and re.fullmatch(r'[a-z0-9_]+_msgs\.msg', node.module)):
                pkg = node.module.split('.')[0]
                used.update(f'{pkg}/msg/{a.name}' for a in node.names)
    assert {'sensor_msgs/msg/PointCloud2', 'trajectory_msgs/msg/JointTrajectory'} <= used
    assert used - set(MESSAGE_TYPES) == set()


def test_reader_refuses_the_channel_naming_the_schema(planted, tmp_path):
    path = tmp_path / 'foreign.mcap'
    with BagWriter(path) as bag:
        evil_channel(bag, '/x')
        bag.add_topic('/h', 'std_msgs/msg/Header')
        bag.write('/h', Header(frame_id='ok'), 2)
    reader = BagReader(path)
    with pytest.raises(BagError, match=f'topic /x: schema refused: type {EVIL}'):
        list(reader.messages())
    assert [m.frame_id for _, m, _, _ in reader.messages('/h')] == ['ok']
    assert len(list(reader.messages(decode=False))) == 2
    assert not_imported(planted)


def test_score_refuses(planted, tmp_path, capsys):
    path = tmp_path / 'score.mcap'
    with BagWriter(path) as bag:
        evil_channel(bag, '/consistent/coordinates')
        evil_channel(bag, '/truth/coordinates')
    assert main(['score', str(path)]) == 2
    err = capsys.readouterr().err
    assert '/consistent/coordinates' in err and EVIL in err
    assert not_imported(planted)


def test_plot_refuses(planted, tmp_path, capsys):
    path = tmp_path / 'plot.mcap'
    with BagWriter(path) as bag:
        evil_channel(bag, '/markers')
        bag.add_topic('/consistent/coordinates', 'trajectory_msgs/msg/JointTrajectory')
        bag.add_topic('/consistent/markers', 'sensor_msgs/msg/PointCloud2')
    code = main(['plot', str(path), '--coordinates', 'P1.x', '-o', str(tmp_path / 'f.png'),
                 '--params', str(PARAMS)])
    err = capsys.readouterr().err
    assert code == 2 and '/markers' in err and EVIL in err
    assert not_imported(planted) and not (tmp_path / 'f.png').exists()


def _mixed_bag(path, n=5):
    with BagWriter(path) as bag:
        evil_channel(bag, '/x')
        bag.add_topic('/h', 'std_msgs/msg/Header')
        for k in range(n):
            bag.write('/h', Header(frame_id=str(k)), 10 + k * 1000)
    return path


def test_replay_of_a_named_foreign_topic_is_an_error(planted, tmp_path):
    from kc_ros.ros import live
    path = _mixed_bag(tmp_path / 'mixed.mcap')
    with pytest.raises(BagError, match=f'topic /x: schema refused: type {EVIL}'):
        live.replay(path, topics=['/x', '/h'], domain_id=DOMAIN)   # before any graph
    assert not_imported(planted)


def test_replay_of_every_topic_skips_the_foreign_one(planted, tmp_path):
    from kc_ros.ros import live
    path = _mixed_bag(tmp_path / 'mixed.mcap')
    result = live.replay(path, rate=100.0, domain_id=DOMAIN)
    assert result.counts == {'/h': 5}
    assert list(result.skipped) == ['/x'] and EVIL in result.skipped['/x']
    assert f'skipped /x: schema refused: type {EVIL}' in result.format()
    assert not_imported(planted)


def test_process_and_info_copy_a_foreign_topic_without_importing(planted, tmp_path, capsys):
    raw, out = tmp_path / 'raw.mcap', tmp_path / 'out.mcap'
    assert main(['fourbar', str(raw), '--noise', 'none', '--duration', '0.1']) == 0
    with_foreign = tmp_path / 'with_foreign.mcap'
    reader = BagReader(raw)
    with BagWriter(with_foreign) as bag:
        for topic in reader.topics():
            bag.add_channel(topic, reader.channel_info(topic))
        for topic, data, log_ns, pub_ns in reader.messages(decode=False):
            bag.write_serialized(topic, data, log_ns, pub_ns)
        evil_channel(bag, '/x')
    assert main(['process', str(with_foreign), str(out), '--params', str(PARAMS)]) == 0
    assert main(['info', str(out)]) == 0
    assert EVIL in capsys.readouterr().out
    assert BagReader(out).topics()['/x'].msg_type == EVIL
    assert not_imported(planted)


def test_record_does_not_subscribe_to_a_type_off_the_list(tmp_path):
    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import String
    from kc_ros.ros import live
    context = Context()
    rclpy.init(context=context, domain_id=DOMAIN)
    try:
        node = rclpy.create_node('off_list_publisher', context=context)
        node.create_publisher(String, '/s', 10)
        ready = []
        result = live.record(tmp_path / 'r.mcap', ['/s'], duration=20.0, domain_id=DOMAIN,
                             on_ready=ready.append, stop=lambda counts: bool(ready))
        node.destroy_node()
    finally:
        context.try_shutdown()
    assert list(result.refused) == ['/s'] and 'std_msgs/msg/String' in result.refused['/s']
    assert result.counts == {} and result.never_seen == []
    assert 'not recorded: /s (std_msgs/msg/String' in result.format()
    assert BagReader(tmp_path / 'r.mcap').topics() == {}
