"""
``kc_bag process`` in blocks (`kc_ros.bag.process_batch`) against the per-message path
(``batch=False``), the oracle: the same messages, log and publish times and order, read
back by our reader and by mcap_ros2. /diagnostics are compared without the values that
measure wall-clock time (two runs of the same path differ there), and their constraint
residual norms (round-off, about 1e-13: `Stream.push_batch` may sum in another order than
`Stream.push`) to 1e-9.
"""

from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from kc_ros.bag.fourbar import fourbar
from kc_ros.bag.mocap_import import import_mocap
from kc_ros.bag.process import process
from kc_ros.bag.process_batch import BatchLoop
from kc_ros.core.errors import BagError
from kc_ros.core.params import load_params
from kc_ros.core.stream import Stream
from kc_ros.io.bagio import BagReader, BagWriter
from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns
from kc_ros.studies.benchmark import make_fourbar_trial

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / 'config' / 'kc_node.yaml'
WALK = ROOT.parent / 'shared' / 'data' / 'opensim_gait2392_subject01_walk1.trc'
GAIT = ROOT / 'config' / 'gait2392_lower_calibrated.yaml'
TIMING = ('period.seconds', 'input_rate_hz', 'step_ms', 'compute_ms', 'latency_ms')
DT = 10_000_000


def messages(path):
    """Every message as (topic, bytes, log ns, publish ns) in read order; /diagnostics as
    their key-values but the timing ones."""
    reader = BagReader(path)
    out = []
    for topic, data, log, pub in reader.messages(decode=False):
        if topic == '/diagnostics':
            msg = reader.decode(topic, data)
            data = tuple((v.key, f'{float(v.value):.9f}' if v.key.startswith('residual.')
                          else v.value) for s in msg.status for v in s.values
                         if not v.key.startswith(TIMING))
        out.append((topic, data, log, pub))
    return out


def both(tmp_path, bag, **kwargs):
    """The summaries and messages of the per-message and the batch run."""
    got = []
    for batch in (False, True):
        out = tmp_path / f'{bag.stem}.{batch}.mcap'
        summary = process(bag, out, force=True, progress=False, batch=batch, **kwargs)
        got.append((summary, messages(out)))
    return got


def assert_same(runs):
    (slow, want), (fast, got) = runs
    assert fast.format().split('\n')[2:] == slow.format().split('\n')[2:]   # but wall time
    assert len(got) == len(want)
    assert got == want


@pytest.fixture(scope='module')
def fourbar_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('bulk') / 'fourbar.mcap'
    fourbar(path, 'gaussian', seed=0, duration=2.5)
    return path


@pytest.mark.parametrize('overrides,zero_lag', [
    ({}, False), ({'smoother.lag_frames': 4}, False), ({}, True)])
def test_batch_gives_the_messages_of_the_per_message_path(tmp_path, fourbar_bag, overrides,
                                                          zero_lag, monkeypatch):
    pushed = []
    original = Stream.push_batch

    def counted(self, t, markers, tags):
        pushed.append(len(t))
        return original(self, t, markers, tags)

    monkeypatch.setattr(Stream, 'push_batch', counted)
    params = load_params(PARAMS, overrides)
    runs = both(tmp_path, fourbar_bag, params=params, zero_lag=zero_lag)
    assert_same(runs)
    frames = runs[0][0].frames_in
    assert frames == 251 and sum(pushed) > 0.5 * frames   # the batch path took runs
    out = tmp_path / f'{fourbar_bag.stem}.True.mcap'
    with open(out, 'rb') as f:   # and an independent reader decodes every message
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = [c.topic for _, c, _, _ in reader.iter_decoded_messages()]
    assert topics.count('/consistent/coordinates') == frames


def bad_bag(path):
    """Frames the pipeline drops mid-stream, clouds it cannot read, two layouts and frame
    ids, a stamp jump, a looping restart and another topic in between."""
    _, markers = make_fourbar_trial('gaussian', seed=1, duration=2.5)
    n, frames = len(markers), []
    for k in range(n):
        header = Header(stamp=stamp_from_ns(k * DT), frame_id='lab' if k < 150 else 'world')
        xyz = np.column_stack([markers[k], np.zeros(2)])
        if k == 120:
            xyz = np.vstack([xyz, xyz[:1]])         # three points
        if k in (130, 131, 200):
            xyz[:] = np.nan                         # all missing
        if k == 135:
            xyz[0] = np.nan
        msg = cloud_from_points(xyz, header, dtype=np.float32 if (k // 60) % 2 else np.float64)
        if k == 140:
            msg.header.stamp = stamp_from_ns(139 * DT)      # not after the previous
        if k == 145:
            msg.fields = msg.fields[:2]                     # no z
        if k == 160:
            msg.header.stamp = stamp_from_ns(k * DT + 5 * 10**9)   # one jump
        if k == 100:
            msg.header.stamp.nanosec = 4_000_000_000               # not a capture time
        frames.append((k * DT, serialize_message(msg)))
    frames.insert(170, (169 * DT + 1, b'\x00\x01\x00\x00\xff'))   # not CDR of a cloud
    loop = [((n + k) * DT, data) for k, (_, data) in enumerate(frames[:40])]
    with BagWriter(path) as bag:
        bag.add_topic('/markers', PointCloud2, qos='best_effort')
        bag.add_topic('/other', PointCloud2)
        for ns, data in frames + loop:
            bag.write_serialized('/markers', data, ns)
            if ns % (3 * DT) == 0:
                bag.write_serialized('/other', data, ns)
    return path


@pytest.mark.parametrize('lag', [0, 3])
def test_batch_drops_and_restarts_as_the_per_message_path(tmp_path, lag, monkeypatch):
    bag = bad_bag(tmp_path / 'bad.mcap')
    inexact, finish = [], BatchLoop.finish

    def counted(self, log_ns):
        inexact.append(self.inexact)
        return finish(self, log_ns)

    monkeypatch.setattr(BatchLoop, 'finish', counted)
    runs = both(tmp_path, bag, params=load_params(PARAMS, {'smoother.lag_frames': lag}))
    assert_same(runs)
    assert inexact == [0]     # every estimate placed by the rule of the batch loop
    text = runs[1][0].format()
    for reason in ('point_count', 'all_missing', 'stamp_order', 'fields', 'undecodable',
                   'stamp_jump', 'bad_stamp'):
        assert f'x {reason} ' in text
    assert 'resets 1' in text     # the loop restarted the stream


@pytest.mark.skipif(not WALK.is_file(), reason=f'{WALK} not found (real gait trial)')
def test_batch_on_a_real_trial_as_the_per_message_path(tmp_path):
    bag = tmp_path / 'walk.mcap'
    import_mocap(WALK, bag, model=GAIT, force=True)
    params = load_params(ROOT / 'config' / 'gait2392_node.yaml')
    assert_same(both(tmp_path, bag, params=params, model=GAIT))


def test_views_stay_on_the_per_message_path_with_the_same_outputs(tmp_path, fourbar_bag):
    slow = tmp_path / 'views.mcap'
    process(fourbar_bag, slow, progress=False, views=True)
    fast = tmp_path / 'fast.mcap'
    process(fourbar_bag, fast, progress=False)
    kept = [m for m in messages(slow)
            if not m[0].startswith(('/consistent/skeleton', '/consistent/poses',
                                    '/consistent/joint_'))]
    assert kept == messages(fast)
    assert len(messages(slow)) > len(kept)


def test_a_corrupt_chunk_leaves_no_output(tmp_path, fourbar_bag):
    raw = bytearray(fourbar_bag.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    bad = tmp_path / 'corrupt.mcap'
    bad.write_bytes(bytes(raw))
    with pytest.raises(BagError, match='corrupt.mcap.*not written'):
        process(bad, tmp_path / 'out.mcap', progress=False)
    assert not (tmp_path / 'out.mcap').exists()
    assert not list(tmp_path.glob('.out.mcap*'))
