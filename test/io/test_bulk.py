"""
Bulk bag I/O against its per-message oracles: the ``mcap`` writer and reader, the
per-message CDR of `kc_ros.io.cdr` and `kc_ros.io.cdr_message`.
"""

import io
from pathlib import Path

from mcap.reader import make_reader, SeekingReader
from mcap.writer import CompressionType, IndexType, Writer
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from kc_ros.core.errors import BagError
from kc_ros.core.estimates import Trajectory
from kc_ros.core.model import load_model
from kc_ros.io.bulk_read import blocks
from kc_ros.io.cdr import cloud_from_cdr, FrameEncoder
from kc_ros.io.cdr_bulk import BulkEncoder, cloud_spec, decode_clouds, markers_from_points
from kc_ros.io.cdr_diagnostics import diagnostics_cdr
from kc_ros.io.cdr_message import serialize
from kc_ros.io.mcap_bulk import ChunkWriter, HEAD_BYTES, MessageBlock
from kc_ros.ros.conversions import (cloud_from_points, diagnostics_from_stats,
                                    markers_from_cloud, stamp_from_ns)

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

CONFIG = Path(__file__).resolve().parents[2] / 'config'
KINDS = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4, '': CompressionType.NONE}


def random_messages(rng, n, channels=3):
    """(channel, log, publish, bytes) with sizes 0..300 and log times out of order."""
    out = []
    for k in range(n):
        size = int(rng.integers(0, 300))
        log = int(k * 1000 + rng.integers(-5000, 5000)) if k > 5 else k * 1000
        out.append((int(rng.integers(1, channels + 1)), max(log, 0), k,
                    rng.integers(0, 256, size, dtype=np.uint8).tobytes()))
    return out


def as_block(messages):
    pad = bytes(HEAD_BYTES)
    size = np.array([len(m[3]) for m in messages], np.int64)
    start = np.cumsum(size + HEAD_BYTES) - size
    buf = np.frombuffer(b''.join(pad + m[3] for m in messages), np.uint8)
    return MessageBlock(buf, start, size, *(np.array([m[i] for m in messages], np.int64)
                                            for i in (0, 1, 2)))


def write_both(messages, compression, chunk_size, cuts):
    """The same file by the mcap writer (one message a call) and by ChunkWriter (blocks)."""
    files = []
    for bulk in (False, True):
        stream = io.BytesIO()
        if bulk:
            w = ChunkWriter(stream, chunk_size=chunk_size, compression=compression)
        else:
            w = Writer(stream, chunk_size=chunk_size, compression=KINDS[compression])
        w.start(profile='ros2', library='test')
        schema = w.register_schema('pkg/msg/T', 'ros2msg', b'int32 a')
        for c in range(3):
            w.register_channel(f'/t{c}', 'cdr', schema, {'k': str(c)})
        if bulk:
            for a, b in zip([0] + cuts, cuts + [len(messages)]):
                w.add_block(as_block(messages[a:b]))
        else:
            seq = {}
            for ch, log, pub, data in messages:
                w.add_message(ch, log, data, pub, seq.get(ch, 0))
                seq[ch] = seq.get(ch, 0) + 1
        w.add_metadata('rosbag2', {'serialized_metadata': 'x: 1'})
        w.finish()
        files.append(stream.getvalue())
    return files


@pytest.mark.parametrize('compression', ['zstd', 'lz4', ''])
def test_chunk_writer_writes_the_bytes_of_the_mcap_writer(compression):
    rng = np.random.default_rng(3)
    messages = random_messages(rng, 700)
    cuts = sorted(rng.choice(np.arange(1, 700), 9, replace=False).tolist())
    mcap_file, bulk_file = write_both(messages, compression, 4096, cuts)
    assert bulk_file == mcap_file
    reader = make_reader(io.BytesIO(bulk_file))   # and mcap reads it back, in log order
    got = [(c.id, m.log_time, m.publish_time, m.data) for _, c, m in reader.iter_messages()]
    want = sorted(messages, key=lambda m: m[1])
    assert sorted(got) == sorted(want) and [g[1] for g in got] == [w[1] for w in want]


def test_blocks_read_what_the_mcap_seeking_reader_reads(tmp_path):
    """Chunks that overlap in time, ties of log times across chunks, with and without
    message indexes: the same messages in the same order as ``SeekingReader``."""
    rng = np.random.default_rng(5)
    messages = random_messages(rng, 900)
    messages[400:420] = [(m[0], 400_000, m[2], m[3]) for m in messages[400:420]]   # ties
    for index in (IndexType.ALL, IndexType.CHUNK):
        path = tmp_path / f'{index}.mcap'
        with open(path, 'wb') as f:
            w = Writer(f, chunk_size=2000, index_types=index)
            w.start()
            schema = w.register_schema('pkg/msg/T', 'ros2msg', b'')
            for c in range(3):
                w.register_channel(f'/t{c}', 'cdr', schema)
            for ch, log, pub, data in messages:
                w.add_message(ch, log, data, pub)
            w.finish()
        with open(path, 'rb') as f:
            reader = SeekingReader(f)
            summary = reader.get_summary()
            want = [(c.id, m.log_time, m.publish_time, m.data)
                    for _, c, m in reader.iter_messages()]
        got, copy = [], io.BytesIO()
        writer = ChunkWriter(copy, chunk_size=3000)   # the blocks, written again
        writer.start()
        writer.register_channel('/t', 'cdr', 0)
        for block in blocks(path, summary):
            assert block.heads   # chunk records: only channel and sequence are rewritten
            writer.add_block(block.with_channels(np.ones(4, np.int64)))
            for k in range(len(block)):
                got.append((int(block.channel[k]), int(block.log[k]), int(block.publish[k]),
                            block.buf[block.start[k]:block.start[k] + block.size[k]].tobytes()))
        writer.finish()
        assert got == want
        again = [(m.channel_id, m.sequence, m.log_time, m.publish_time, m.data)
                 for _, _, m in make_reader(io.BytesIO(copy.getvalue())).iter_messages(
                     log_time_order=False)]
        assert again == [(1, k, w[1], w[2], w[3]) for k, w in enumerate(want)]


def test_a_corrupt_chunk_is_a_bag_error_naming_the_file(tmp_path):
    path = tmp_path / 'bad.mcap'
    with open(path, 'wb') as f:
        w = Writer(f, chunk_size=1000, compression=CompressionType.NONE)
        w.start()
        ch = w.register_channel('/t', 'cdr', w.register_schema('pkg/msg/T', 'ros2msg', b''))
        for k in range(100):
            w.add_message(ch, k, bytes(50), k)
        w.finish()
    with open(path, 'rb') as f:
        summary = SeekingReader(f).get_summary()
    raw = bytearray(path.read_bytes())
    raw[summary.chunk_indexes[1].chunk_start_offset + 200] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(BagError, match='bad.mcap: .*chunk at byte .*CRC'):
        list(blocks(path, summary))


def cloud(rng, k, n_points, dtype, frame_id='lab', extra=False, height=1):
    points = rng.normal(size=(n_points, 3))
    points[rng.random(n_points) < 0.2] = np.nan
    if n_points > 2:
        points[1] = 0.0    # the occlusion code
    msg = cloud_from_points(points, Header(stamp=stamp_from_ns(k * 10_000_000 + 7),
                                           frame_id=frame_id), dtype=dtype)
    if extra:   # an intensity field after z, point_step padded
        size = np.dtype(dtype).itemsize
        msg.fields.append(PointField(name='intensity', offset=3 * size, datatype=7, count=1))
        raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(n_points, 3 * size)
        msg.data = np.hstack([raw, np.full((n_points, 8), 9, np.uint8)]).tobytes()
        msg.point_step = 3 * size + 8
        msg.row_step = msg.point_step * n_points
    if height == 2:
        msg.height, msg.width = 2, n_points // 2
        msg.row_step = msg.point_step * msg.width
    return serialize_message(msg)


@pytest.mark.parametrize('dtype,extra,height', [(np.float64, False, 1), (np.float32, False, 1),
                                                (np.float32, True, 1), (np.float64, True, 2)])
def test_decode_clouds_reads_what_the_per_message_path_reads(dtype, extra, height):
    rng = np.random.default_rng(11)
    datas = [cloud(rng, k, 6, dtype, 'lab' if k % 3 else 'world', extra, height)
             for k in range(40)]
    datas[5] = cloud(rng, 5, 7, dtype)                        # another point count
    datas[8] = datas[8][:-3]                                   # cut short
    bad = PointCloud2()
    bad.header.stamp.nanosec = 2_000_000_000                   # not a capture time
    datas[9] = cloud(rng, 9, 6, dtype, 'lab', extra, height)
    datas[9] = datas[9][:8] + (2_000_000_000).to_bytes(4, 'little') + datas[9][12:]
    datas[13] = cloud(rng, 13, 6, dtype, 'la\x00', extra, height)   # a NUL in the frame id
    at = cloud_spec(datas[4]).layout_at + 18      # the padding after the field name 'x'
    datas[4] = datas[4][:at] + b'\xab\xcd' + datas[4][at + 2:]   # (rclpy leaves garbage)
    buf = np.frombuffer(b''.join(datas), np.uint8)
    size = np.array([len(d) for d in datas], np.int64)
    start = np.cumsum(size) - size
    taken = {}
    for ref in (0, 1):    # the two frame ids have two layouts (frame id lengths)
        spec = cloud_spec(datas[ref])
        got = decode_clouds(buf, start, size, spec)
        for row, i in enumerate(got.index.tolist()):
            taken[i] = (got.stamp_ns[row], got.frame_ids[row], got.points[row])
    assert sorted(taken) == [i for i in range(40) if i not in (5, 8, 9, 13)]
    for alone in (9, 13):   # a block of messages it does not read: none read, no error
        got = decode_clouds(buf, start[alone:alone + 1], size[alone:alone + 1],
                            cloud_spec(datas[1]))
        assert len(got.index) == len(got.stamp_ns) == len(got.points) == 0
    for i, (ns, fid, points) in taken.items():
        msg = cloud_from_cdr(datas[i])
        assert ns == msg.sec * 10**9 + msg.nanosec and fid == msg.frame_id
        want = markers_from_cloud(msg, 6)
        np.testing.assert_array_equal(markers_from_points(points[None], 6)[0], want)
        order = np.array([2, -1, 0, 5])   # input.marker_names: model markers' points
        mapped = markers_from_points(points[None], 4, order)[0]
        np.testing.assert_array_equal(mapped[[0, 2, 3]], want[[2, 0, 5]])
        assert np.isnan(mapped[1]).all()


def estimates(model, n, rng):
    nc, npt = len(model.coordinate_names), model.n_points
    traj = {f: rng.normal(size=(n, nc)) for f in ('q', 'qd', 'qdd')}
    traj.update({f: rng.normal(size=(n, npt, 3))
                 for f in ('points', 'point_velocities', 'point_accelerations')})
    traj['points'][3, 0] = np.nan
    traj['point_accelerations'][4, 1, 2] = np.inf
    zeros = np.zeros(n)
    return Trajectory(t=zeros, residual=zeros, velocity_residual=zeros,
                      acceleration_residual=zeros, iterations=zeros.astype(int),
                      converged=np.ones(n, bool), restarted=np.zeros(n, bool),
                      point_status=rng.integers(0, 5, (n, npt)).astype(np.int8), dropped=[],
                      **traj)


LEG = {'name': 'leg', 'dimension': 3, 'markers': ['A', 'B', 'C'],
       'bodies': {'thigh': ['A', 'B', 'C']}}


@pytest.mark.parametrize('model', [CONFIG / 'fourbar.yaml', 'leg'])
def test_bulk_encoder_writes_the_bytes_of_the_frame_encoder_on_every_topic(model):
    model = load_model(dict(LEG), source='test') if model == 'leg' else load_model(model)
    rng = np.random.default_rng(2)
    traj = estimates(model, 9, rng)
    enc, bulk = FrameEncoder(model), BulkEncoder(model)
    stamps = np.array([0, 1, 999_999_999, 10**9, 123 * 10**9 + 45, 5, 6, 7, 8], np.int64)
    for frame_id, rows in (('lab', np.arange(9)), ('', np.array([2, 5])),
                           ('a/much/longer_frame', np.array([7, 0, 3]))):
        buf, start, size = bulk.encode(stamps[rows], frame_id, traj, rows)
        for j, row in enumerate(rows.tolist()):
            head = enc.header(int(stamps[row]), frame_id)
            want = [enc.status_cloud(head, traj.points[row], traj.point_status[row]),
                    enc.cloud(head, traj.point_velocities[row]),
                    enc.cloud(head, traj.point_accelerations[row]),
                    enc.trajectory(head, traj.q[row], traj.qd[row], traj.qdd[row]),
                    enc.joint_state(head, traj.q[row], traj.qd[row])]
            got = [buf[start[j, k]:start[j, k] + size[j, k]].tobytes() for k in range(5)]
            assert got == want


def test_diagnostics_cdr_is_the_serialized_message_of_diagnostics_from_stats():
    from diagnostic_msgs.msg import DiagnosticArray
    stats = {'level': 'WARN', 'message': 'dropped ä frame', 'frames': 3, 'rate': 99.5,
             'model': 'fourbar', 'x': np.float64(0.1)}
    for values in (stats, {}, {'level': 2, 'k': ''}):
        for ns in (0, 1_500_000_001, 10**18):
            want = serialize(diagnostics_from_stats(values, stamp_from_ns(ns), '/kc_node',
                                                    '/markers'))
            got = diagnostics_cdr(values, ns, '/kc_node', '/markers')
            assert got == want
            assert deserialize_message(got, DiagnosticArray).status[0].hardware_id == \
                '/markers'
    with pytest.raises(ValueError, match='diagnostic level'):
        diagnostics_cdr({'level': 'LOUD'}, 0, '/kc_node', '/markers')


def test_a_failing_chunk_write_is_a_bag_error_and_leaves_no_file(tmp_path, monkeypatch):
    """The chunks are compressed and written by a thread: its error still reaches the
    caller (a full disk, as `BagWriter` reports it), and no file is left."""
    from kc_ros.io.bagio import BagWriter

    def full(self, *args):
        raise OSError(28, 'No space left on device')

    monkeypatch.setattr(ChunkWriter, '_write_chunk', full)
    path = tmp_path / 'full.mcap'
    writer = BagWriter(path, bulk=True, chunk_size=1000)
    writer.add_topic('/markers', PointCloud2)
    rng = np.random.default_rng(1)
    block = as_block([(writer.channel_id('/markers'), k, k, rng.bytes(100))
                      for k in range(200)])
    with pytest.raises(BagError, match='full.mcap: cannot write: No space left'):
        writer.write_block(block)
        writer.close()
    assert list(tmp_path.iterdir()) == []


def test_a_bulk_bag_writer_writes_the_file_of_the_default_one(tmp_path):
    """``BagWriter(bulk=True)`` (message by message and in blocks) against the mcap one."""
    from kc_ros.io.bagio import BagWriter
    rng = np.random.default_rng(4)
    messages = [(f'/t{k % 2}', rng.bytes(int(rng.integers(1, 900))), 1000 * k, 1000 * k + 1)
                for k in range(3000)]
    files = []
    for kind in ('mcap', 'bulk', 'blocks'):
        path = tmp_path / kind / 'bag.mcap'
        path.parent.mkdir()
        with BagWriter(path, bulk=kind != 'mcap') as bag:
            for topic in ('/t0', '/t1'):
                bag.add_topic(topic, PointCloud2)
            if kind == 'blocks':
                ids = {t: bag.channel_id(t) for t in ('/t0', '/t1')}
                for part in (messages[:1234], messages[1234:]):
                    bag.write_block(as_block([(ids[t], log, pub, data)
                                              for t, data, log, pub in part]))
            else:
                for topic, data, log, pub in messages:
                    bag.write_serialized(topic, data, log, pub)
        files.append(path.read_bytes())
    assert files[1] == files[0] and files[2] == files[0]
